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


def params_yaml(node, header=''):
    """Write the node's declared parameters as ``node: ros__parameters:`` YAML text.

    Each value is the declared default, with its description and range as a comment.
    Empty lists cannot be typed in a params file: they appear commented out.
    """
    lines = [f'# {line}' if line else '#' for line in header.splitlines()]
    lines += [f'{node.get_name()}:', '  ros__parameters:']
    for name in sorted(node._parameters):
        if name in ('use_sim_time', 'start_type_description_service'):
            continue
        d = node.describe_parameter(name)
        rng = ''
        if d.floating_point_range:
            r = d.floating_point_range[0]
            rng = f' [{r.from_value!r}, {r.to_value!r}]'
        elif d.integer_range:
            r = d.integer_range[0]
            rng = f' [{r.from_value}, {r.to_value}]'
        ro = ' (read-only)' if d.read_only else ''
        lines.append(f'    # {d.description}{rng}{ro}')
        p = node.get_parameter_or(name, None)
        v = p.value if p is not None else None
        if v is None or (isinstance(v, (list, tuple)) and len(v) == 0):
            lines.append(f'    # {name}: []')
        else:
            lines.append(f'    {name}: {_yaml_value(v)}')
    return '\n'.join(lines) + '\n'


def _yaml_value(v):
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, str):
        return "''" if v == '' else repr(v)
    if isinstance(v, float):
        r = repr(v)
        if 'e' in r and '.' not in r:   # YAML 1.1 reads 5e-05 as a string
            r = r.replace('e', '.0e')
        return r
    if isinstance(v, (list, tuple)) or hasattr(v, 'tolist'):
        return '[' + ', '.join(_yaml_value(x) for x in list(v)) + ']'
    return str(v)
