"""
ROS parameters generated from the core schemas, with the same dotted names.

Every key of :class:`~rangereg_ros.core.config.RegistrationConfig`,
:class:`~rangereg_ros.odometry.PipelineConfig` and (when the nonrigid module is present)
``MotionConfig`` is declared with an explicit type (so an empty list is a ``string_array``,
never a byte array), its description and its range. The ``preset`` parameter selects a shipped
preset whose values become the declared defaults, so parameters given explicitly (``-p``, a
params file, ``parameter_overrides``) override the preset. Run-time changes are validated by
building the candidate configurations; the first error is the refusal reason.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
import sys
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

from rangereg_ros.core.config import (config_dirs, DEFAULT_PRESET, default_config, ParamSpec,
                                      preset_names, read_yaml_config, RegistrationConfig,
                                      split_core_keys, unflatten)
from rangereg_ros.odometry.config import pipeline_keys, PipelineConfig
from rangereg_ros.core.types import ConfigError

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

try:   # the nonrigid motion analysis is optional (issue 5)
    from rangereg_ros.core.nonrigid import MotionConfig
except ImportError:   # pragma: no cover - depends on the checkout
    MotionConfig = None

_INT_MIN, _INT_MAX = -2 ** 63, 2 ** 63 - 1


@dataclass
class Configs:
    """Everything one set of parameter values means."""

    registration: RegistrationConfig
    pipeline: PipelineConfig
    motion: Any                 # MotionConfig or None
    node: Dict[str, Any]        # node-level values by dotted name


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


def plain_value(value: Any) -> Any:
    """Convert an rclpy parameter value to plain Python (arrays become lists)."""
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    try:
        return list(value)
    except TypeError:
        return value


def descriptor(spec: ParamSpec, read_only: bool = False) -> ParameterDescriptor:
    """Build a ParameterDescriptor with type, description (choices appended) and range."""
    doc = spec.doc or spec.name
    if spec.choices:
        doc += f' (one of: {", ".join(map(str, spec.choices))})'
    desc = ParameterDescriptor(name=spec.name, type=ros_type(spec).value, description=doc,
                               read_only=read_only)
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


def preset_path(name: str) -> Optional[Path]:
    """
    Resolve a preset name or YAML path; None for the built-in defaults.

    ``default`` falls back to the schema defaults when no ``default`` preset is installed.
    """
    name = name or DEFAULT_PRESET
    p = Path(name).expanduser()
    if p.suffix in ('.yaml', '.yml') or p.exists():
        if not p.is_file():
            raise ConfigError(f'preset file {name} does not exist')
        return p
    for d in config_dirs():
        cand = d / f'{name}.yaml'
        if cand.is_file():
            return cand
    if name == DEFAULT_PRESET:
        return None
    raise ConfigError(f'unknown preset {name!r}; presets: {", ".join(preset_names()) or "none"}'
                      ' (or give a YAML file path)')


def _flat(nested: Dict[str, Any], prefix: str = '') -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for k, v in nested.items():
        if isinstance(v, dict):
            out.update(_flat(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


class ParameterSchema:
    """
    The node's full parameter set for one preset: specs, defaults and validation.

    Parameters
    ----------
    preset : str
        Preset name (``config/<name>.yaml``) or YAML path.
    node_specs : sequence of ParamSpec
        The node's own (ROS-only) parameters.

    """

    def __init__(self, preset: str, node_specs: Sequence[ParamSpec] = ()) -> None:
        self.preset = preset or DEFAULT_PRESET
        self.path = preset_path(self.preset)
        nested = read_yaml_config(self.path) if self.path is not None else {}
        core, rest = split_core_keys(nested)
        reg = default_config().updated(core)
        pkeys = set(pipeline_keys())
        pipe = PipelineConfig().updated({k: v for k, v in rest.items() if k in pkeys})
        motion_rest = rest.get('motion', {}) if isinstance(rest.get('motion'), dict) else {}
        node_defaults = {s.name: s.default for s in node_specs}
        motion_values = {}
        for k, v in _flat(motion_rest, 'motion.').items():
            if k not in node_defaults:
                motion_values[k] = v
        motion = None
        if MotionConfig is not None:
            motion = MotionConfig().with_overrides(motion_values)
        self.unknown_preset_keys: List[str] = []
        for k, v in _flat({k: v for k, v in rest.items()
                           if k not in pkeys and k != 'motion'}).items():
            if k in node_defaults:
                node_defaults[k] = v
            else:
                self.unknown_preset_keys.append(k)
        for k, v in _flat(motion_rest, 'motion.').items():
            if k in node_defaults:
                node_defaults[k] = v
        self.core_specs = reg.specs()
        self.pipeline_specs = pipe.specs()
        self.motion_specs = list(motion.specs()) if motion is not None else []
        self.node_specs = [ParamSpec(s.name, s.type, node_defaults[s.name], s.doc, s.range,
                                     s.choices, s.element_type) for s in node_specs]
        self.specs = (self.core_specs + self.pipeline_specs + self.motion_specs
                      + self.node_specs)
        names = [s.name for s in self.specs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f'parameter name(s) declared twice: {", ".join(dup)}')
        self.by_name = {s.name: s for s in self.specs}
        self._core_names = {s.name for s in self.core_specs}
        self._pipe_names = {s.name for s in self.pipeline_specs}
        self._motion_names = {s.name for s in self.motion_specs}
        self._node_names = {s.name for s in self.node_specs}

    def defaults(self) -> Dict[str, Any]:
        return {s.name: plain_value(s.default) for s in self.specs}

    def build(self, values: Dict[str, Any]) -> Configs:
        """Build validated configurations from flat values; ConfigError names the bad value."""
        reg_vals = {k: plain_value(v) for k, v in values.items() if k in self._core_names}
        pipe_vals = {k: plain_value(v) for k, v in values.items() if k in self._pipe_names}
        motion_vals = {k: plain_value(v) for k, v in values.items() if k in self._motion_names}
        node_vals = {k: plain_value(v) for k, v in values.items() if k in self._node_names}
        reg = default_config().updated(unflatten(reg_vals))
        pipe = PipelineConfig().with_overrides(pipe_vals)
        motion = MotionConfig().with_overrides(motion_vals) if MotionConfig is not None \
            else None
        for name, value in node_vals.items():
            check_spec(self.by_name[name], value)
        return Configs(reg, pipe, motion, node_vals)


def check_spec(spec: ParamSpec, value: Any) -> None:
    """Range and choice check of one node-level value (ConfigError naming it)."""
    if spec.choices is not None and value not in spec.choices:
        raise ConfigError(f'{spec.name} must be one of {", ".join(map(str, spec.choices))}, '
                          f'got {value!r}')
    if spec.range is not None and isinstance(value, (int, float)):
        lo, hi = spec.range
        if (lo is not None and value < lo) or (hi is not None and value > hi) \
                or (isinstance(value, float) and math.isnan(value)):
            raise ConfigError(f'{spec.name} must be in [{lo}, {hi}], got {value!r}')
    if spec.type in (list, tuple) and spec.element_type is float and spec.range is not None:
        for v in value:
            check_spec(ParamSpec(spec.name, float, None, range=spec.range), v)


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


def declare_preset(node: Any, default: str = DEFAULT_PRESET) -> str:
    """Declare the read-only ``preset`` parameter and return its value."""
    spec = ParamSpec('preset', str, default,
                     'shipped preset (config/<name>.yaml) or YAML path; explicit parameters '
                     'override its values')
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
