"""Declaring parameters with descriptors, ranges and one validation path."""

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)


def declare(node, name, default, description, lo=None, hi=None, read_only=False):
    """Declare ``name`` with a descriptor; numeric ranges are enforced by rclpy itself."""
    d = ParameterDescriptor(description=description, read_only=read_only)
    if lo is not None and isinstance(default, bool) is False:
        if isinstance(default, int):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif isinstance(default, float):
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo), to_value=float(hi), step=0.0)]
    return node.declare_parameter(name, default, d).value


def result(ok, reason=''):
    """Build the SetParametersResult of an on-set callback."""
    return SetParametersResult(successful=ok, reason=reason)


def log_effective(node, names):
    """Log every parameter's effective value once at start-up."""
    def value(n):
        p = node.get_parameter_or(n, None)
        return p.value if p is not None and p.value is not None else []
    vals = ', '.join(f'{n}={value(n)!r}' for n in names)
    node.get_logger().info(f'parameters: {vals}')


def declare_string_list(node, name, description, read_only=True):
    """Declare a string-array parameter whose default is the empty list."""
    from rclpy.parameter import Parameter
    d = ParameterDescriptor(description=description + ' (default: [])', read_only=read_only)
    value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY, d).value
    return list(value) if value else []
