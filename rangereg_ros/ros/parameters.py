"""
The node's configuration schema declared as ROS parameters, with the same dotted names.

The schema itself is plain data (:mod:`rangereg_ros.odometry.node_config`). Every key is
declared with an explicit type (so an empty list is a ``string_array``, never a byte array),
its description and its range. The ``preset`` parameter selects a shipped preset whose values
become the declared defaults, so parameters given explicitly (``-p``, a params file,
``parameter_overrides``) override the preset. Run-time changes are validated by building the
candidate configurations (``ParameterSchema.build``); the first error is the refusal reason.
"""

from __future__ import annotations

import sys
from typing import Any, Dict, Iterable, List, Tuple

from rangereg_ros.core.config import ParamSpec, plain_value
from rangereg_ros.odometry.config import LASER_PRESET, NODE_DEFAULT_PRESET
from rangereg_ros.odometry.node_config import ParameterSchema
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

_INT_MIN, _INT_MAX = -2 ** 63, 2 ** 63 - 1


def ros_type(spec: ParamSpec) -> Parameter.Type:
    """Return the explicit ROS type of a spec (lists by element type; empty lists included)."""
    if spec.type is bool:
        return Parameter.Type.BOOL
    if spec.type is int:
        return Parameter.Type.INTEGER
    if spec.type is float:
        return Parameter.Type.DOUBLE
    if spec.type is str:
        return Parameter.Type.STRING
    if spec.type in (list, tuple):
        elem = spec.element_type or str
        if elem is float:
            return Parameter.Type.DOUBLE_ARRAY
        if elem is int:
            return Parameter.Type.INTEGER_ARRAY
        if elem is bool:
            return Parameter.Type.BOOL_ARRAY
        return Parameter.Type.STRING_ARRAY
    raise TypeError(f'parameter {spec.name}: no ROS type for {spec.type!r}')


def ros_value(spec: ParamSpec, value: Any) -> Any:
    """Return a Python value in the form rclpy wants for the spec's type."""
    if spec.type in (list, tuple):
        elem = spec.element_type or str
        return [elem(v) for v in value]
    if spec.type is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def descriptor(spec: ParamSpec, read_only: bool = False) -> ParameterDescriptor:
    """Build a ParameterDescriptor with type, description (choices appended) and range."""
    doc = spec.doc or spec.name
    if spec.choices:
        doc += f' (one of: {", ".join(map(str, spec.choices))})'
    desc = ParameterDescriptor(name=spec.name, type=ros_type(spec).value, description=doc,
                               read_only=read_only, dynamic_typing=_bool_or_choice(spec))
    if spec.range is not None:
        lo, hi = spec.range
        if spec.type is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(lo) if lo is not None else -sys.float_info.max,
                to_value=float(hi) if hi is not None else sys.float_info.max, step=0.0)]
        elif spec.type is int:
            desc.integer_range = [IntegerRange(
                from_value=int(lo) if lo is not None else _INT_MIN,
                to_value=int(hi) if hi is not None else _INT_MAX, step=0)]
    return desc


def _bool_or_choice(spec: ParamSpec) -> bool:
    """
    Tell whether a string choice also takes bools (``deskew``: auto, true or false).

    Such a parameter is declared dynamically typed, so that ``-p deskew:=true``, a params file's
    ``deskew: false`` and ``ros2 param set ... deskew false`` (all bools to rclpy) keep working;
    the schema turns the bool into 'true' / 'false' and refuses any other type.
    """
    return bool(spec.type is str and spec.choices and {'true', 'false'} <= set(spec.choices))


def _coerce_int_overrides(node: Any, specs: Iterable[ParamSpec]) -> None:
    """Let ``-p max_range:=50`` set a double parameter (rclpy refuses an int otherwise)."""
    overrides = getattr(node, '_parameter_overrides', None)
    if not isinstance(overrides, dict):
        return
    for s in specs:
        p = overrides.get(s.name)
        if p is None:
            continue
        if s.type is float and p.type_ == Parameter.Type.INTEGER:
            overrides[s.name] = Parameter(s.name, Parameter.Type.DOUBLE, float(p.value))
        elif ros_type(s) == Parameter.Type.DOUBLE_ARRAY \
                and p.type_ == Parameter.Type.INTEGER_ARRAY:
            overrides[s.name] = Parameter(s.name, Parameter.Type.DOUBLE_ARRAY,
                                          [float(v) for v in p.value])


def declare_preset(node: Any, input_spec: ParamSpec) -> str:
    """
    Declare the read-only ``input`` and ``preset`` parameters; return the preset in effect.

    ``preset`` defaults by input: :data:`LASER_PRESET` for ``input: laser_scan``, else
    :data:`NODE_DEFAULT_PRESET`, as ``rangereg odometry`` picks by the input it reads.
    """
    node.declare_parameter('input', input_spec.default,
                           descriptor(input_spec, read_only=True))
    kind = str(node.get_parameter('input').value)
    default = LASER_PRESET if kind == 'laser_scan' else NODE_DEFAULT_PRESET
    spec = ParamSpec('preset', str, default,
                     'shipped preset (config/<name>.yaml) or YAML path; explicit parameters '
                     f'override its values (default: {LASER_PRESET} for input laser_scan, '
                     f'else {NODE_DEFAULT_PRESET})')
    node.declare_parameter('preset', default, descriptor(spec, read_only=True))
    return str(node.get_parameter('preset').value)


def declare_all(node: Any, schema: ParameterSchema,
                read_only: Iterable[str] = ()) -> Dict[str, Any]:
    """Declare every spec of ``schema`` on ``node``; returns the flat values in effect."""
    ro = set(read_only)
    _coerce_int_overrides(node, schema.specs)
    decl: List[Tuple[str, Any, ParameterDescriptor]] = []
    for s in schema.specs:
        decl.append((s.name, Parameter.Type(ros_type(s)) if _is_empty_list(s) else
                     ros_value(s, s.default), descriptor(s, s.name in ro)))
    for name, value, desc in decl:
        if node.has_parameter(name):      # declared before the schema (declare_preset)
            continue
        # an empty list default is declared by type, or rclpy would guess byte_array
        node.declare_parameter(name, value, desc)
    return current_values(node, schema)


def _is_empty_list(spec: ParamSpec) -> bool:
    return spec.type in (list, tuple) and len(spec.default) == 0


def current_values(node: Any, schema: ParameterSchema) -> Dict[str, Any]:
    """Flat values of every schema parameter (unset empty lists read as [])."""
    out = {}
    for s in schema.specs:
        p = node.get_parameter(s.name)
        out[s.name] = [] if p.type_ == Parameter.Type.NOT_SET else plain_value(p.value)
    return out
