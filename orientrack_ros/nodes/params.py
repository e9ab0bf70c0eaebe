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
    vals = ', '.join(f'{n}={node.get_parameter(n).value!r}' for n in names)
    node.get_logger().info(f'parameters: {vals}')
