"""
One configuration schema for Python, YAML presets and ROS parameters.

The schema is a tree of sections. Stage sections (``sampling``, ``matching``,
``weighting``, ``rejection``) hold the selected variant name(s) plus the parameters of
*every* registered variant, nested under the variant name, so that the whole tree can be
declared statically as ROS parameters (``sampling.voxel.voxel_size``). Plain sections
(``convergence``, ``features``, ``schedule``) are dataclasses. Flat dotted names are
identical in the dataclasses, the YAML files and the ROS parameters.

Every dataclass section of every schema (these, the odometry pipeline's, the motion
analysis') goes through the same three helpers: :func:`section_specs` (flat
:class:`ParamSpec` list), :func:`section_dict` (YAML form) and :func:`replace_section`
(coercion, unknown keys listing the known ones, range and choice checks, nested sections).

Three different things are "defaults":

- :func:`default_config`: the schema's built-in values, no preset read;
- the ``default`` preset (:data:`DEFAULT_PRESET`, ``config/default.yaml``): what
  :func:`load_config` and ``rangereg align`` use when no preset is named;
- the node's preset (``rangereg_ros.odometry.NODE_DEFAULT_PRESET``, ``lidar_odometry``) and
  ``config/node_default.yaml``, the node's parameter file built on it.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
import functools
import os
from pathlib import Path
import sys
import typing
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import yaml

from . import matching, metrics, rejection, sampling, solvers, weighting
from .registry import check_range, Registry
from .types import ConfigError


@dataclass(frozen=True)
class ParamSpec:
    """One flat parameter of the schema: dotted name, Python type, default, doc, range."""

    name: str
    type: type            # bool, int, float, str or list (element_type gives the items)
    default: Any
    doc: str = ''
    range: Optional[Tuple[Any, Any]] = None
    choices: Optional[Tuple[str, ...]] = None
    element_type: Optional[type] = None  # for lists


@functools.lru_cache(maxsize=None)
def _type_hints(cls: type) -> Dict[str, Any]:
    return typing.get_type_hints(cls)


def _field_type(cls: type, f: dataclasses.Field) -> Tuple[type, Optional[type]]:
    tp = _type_hints(cls)[f.name]
    origin = typing.get_origin(tp)
    if origin is typing.Union:   # Optional[X]
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        tp = args[0]
        origin = typing.get_origin(tp)
    if origin in (list, tuple, List, Tuple):
        args = typing.get_args(tp)
        return list, (args[0] if args else str)
    return tp, None


def coerce_value(name: str, value: Any, tp: type, elem: Optional[type] = None) -> Any:
    """Strictly coerce a YAML, CLI or ROS value to the declared type, or raise ConfigError."""
    if tp is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, str) and value.lower() in ('true', 'false', '1', '0'):
            return value.lower() in ('true', '1')
        raise ConfigError(f'{name} expects a bool, got {value!r}')
    if tp is int:
        if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(f'{name} expects an integer, got {value!r}')
    if tp is float:
        if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
                value, (bool, np.bool_)):
            v = float(value)
        elif isinstance(value, str):
            try:
                v = float(value)
            except ValueError:
                raise ConfigError(f'{name} expects a number, got {value!r}') from None
        else:
            raise ConfigError(f'{name} expects a number, got {value!r}')
        if not np.isfinite(v):
            raise ConfigError(f'{name} must be finite, got {value!r}')
        return v
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f'{name} expects a string, got {value!r}')
    if tp is list:
        if isinstance(value, str):
            s = value.strip()
            if s.startswith('[') and s.endswith(']'):
                s = s[1:-1]
            value = [v.strip() for v in s.split(',') if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{name} expects a list, got {value!r}')
        return tuple(coerce_value(f'{name}[{i}]', v, elem or str) for i, v in enumerate(value))
    return value


def plain_value(value: Any) -> Any:
    """Plain Python form of a value: tuples and arrays (rclpy's included) become lists."""
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    if isinstance(value, dict):
        return {k: plain_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_value(v) for v in value]
    try:
        return list(value)
    except TypeError:
        return value


# --------------------------------------------------------------------------- sections
def _dotted(owner: str, name: Any) -> str:
    return f'{owner}.{name}' if owner else str(name)


def _is_section(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def section_specs(owner: str, obj: Any) -> List[ParamSpec]:
    """
    Flat parameters of the dataclass section ``obj``, named ``<owner>.<field>``.

    ``owner`` is the section's dotted name ('' at the top level). A field holding a dataclass
    is a nested section (``<owner>.<field>.<subfield>``). A field's ``metadata`` gives its
    ``doc``, ``range`` and ``choices``; the values of ``obj`` are the defaults.
    """
    specs: List[ParamSpec] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = _dotted(owner, f.name)
        if _is_section(value):
            specs += section_specs(name, value)
            continue
        tp, elem = _field_type(type(obj), f)
        choices = f.metadata.get('choices')
        specs.append(ParamSpec(name, tp, value, f.metadata.get('doc', ''),
                               f.metadata.get('range'),
                               tuple(choices) if choices is not None else None, elem))
    return specs


def section_dict(obj: Any) -> Dict[str, Any]:
    """Nested plain dict (the YAML form) of the dataclass section ``obj``."""
    return {f.name: (section_dict(getattr(obj, f.name)) if _is_section(getattr(obj, f.name))
                     else plain_value(getattr(obj, f.name)))
            for f in dataclasses.fields(obj)}


def replace_section(owner: str, obj: Any, values: Any, title: str = '') -> Any:
    """
    Return a validated copy of the dataclass section ``obj`` with nested ``values`` applied.

    Values are coerced to the declared field types; an unknown key raises ConfigError
    ``unknown [<title> ]parameter(s) <owner>.<key>; known: <fields>``; a value outside its
    ``range`` or ``choices`` raises ``<owner>.<key> must be in [lo, hi] | one of ...,
    got <value>``. A field holding a dataclass is a nested section and takes a mapping.

    Parameters
    ----------
    owner : str
        Dotted name of the section ('' at the top level of a schema).
    obj : dataclass instance
        The section to start from.
    values : dict
        ``{field: value}``, nested for sub-sections.
    title : str
        Name of the schema in messages (``motion``, ``pipeline``); also names a top-level
        section (``owner`` '') in errors of the dataclass' own checks.

    """
    where = owner or (f'{title} configuration' if title else 'configuration')
    if not isinstance(values, dict):
        raise ConfigError(f'{where} must be a mapping, got {values!r}')
    fields = {f.name: f for f in dataclasses.fields(obj)}
    unknown = sorted(set(values) - set(fields), key=str)
    if unknown:
        listed = ', '.join(_dotted(owner, u) for u in unknown)
        kind = f'{title} ' if title else ''
        raise ConfigError(f'unknown {kind}parameter(s) {listed}; '
                          f'known: {", ".join(sorted(fields)) or "none"}')
    kw = {}
    for k, v in values.items():
        current = getattr(obj, k)
        if _is_section(current):
            kw[k] = replace_section(_dotted(owner, k), current, v, title)
        else:
            tp, elem = _field_type(type(obj), fields[k])
            kw[k] = coerce_value(_dotted(owner, k), v, tp, elem)
    try:
        new = dataclasses.replace(obj, **kw)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f'{owner or title or type(obj).__name__}: {err}') from None
    check_range(owner, new)
    return new


class StageConfig:
    """A stage section: the selected variant(s) and the parameters of every variant."""

    def __init__(self, stage: str, registry: Registry, method: Any, multiple: bool = False,
                 options: Optional[Dict[str, Any]] = None) -> None:
        self.stage = stage
        self.registry = registry
        self.multiple = multiple
        self.options = {n: registry.create(n) for n in registry.names()}
        if options:
            self.options.update(options)
        self.method = method
        self.validate()

    @property
    def key(self) -> str:
        return 'methods' if self.multiple else 'method'

    def validate(self) -> None:
        names = self.method if self.multiple else (self.method,)
        for n in names:
            self.registry.get(n)   # raises ConfigError naming the known variants

    def selected(self) -> Any:
        """Return the configured variant instance(s)."""
        if self.multiple:
            return tuple(self.options[n] for n in self.method)
        return self.options[self.method]

    def specs(self) -> List[ParamSpec]:
        names = self.registry.names()
        if self.multiple:
            head = ParamSpec(f'{self.stage}.methods', list, tuple(self.method),
                             f'{self.stage} variants applied in order: {", ".join(names)}',
                             element_type=str)
        else:
            head = ParamSpec(f'{self.stage}.method', str, self.method,
                             f'{self.stage} variant: {", ".join(names)}', choices=tuple(names))
        out = [head]
        for n in names:
            out += section_specs(f'{self.stage}.{n}', self.options[n])
        return out

    def to_dict(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {self.key: list(self.method) if self.multiple else self.method}
        for n in self.registry.names():
            vals = section_dict(self.options[n])
            if vals:
                d[n] = vals
        return d

    def updated(self, values: Dict[str, Any]) -> 'StageConfig':
        new = copy.copy(self)
        new.options = dict(self.options)
        for k, v in values.items():
            if k == self.key:
                tp = list if self.multiple else str
                new.method = coerce_value(f'{self.stage}.{k}', v, tp, str)
            elif k in new.options:
                new.options[k] = replace_section(f'{self.stage}.{k}', new.options[k], v)
            else:
                alt = 'methods' if k == 'method' else ('method' if k == 'methods' else None)
                hint = f' (did you mean {self.stage}.{alt}?)' if alt == self.key else ''
                raise ConfigError(
                    f'unknown key {self.stage}.{k}{hint}; known: {self.key}, '
                    f'{", ".join(self.registry.names())}')
        new.validate()
        return new


@dataclass(frozen=True)
class ConvergenceCriteria:
    """When the ICP loop stops (Besl-McKay 1992 use the relative error change)."""

    max_iterations: int = field(default=30, metadata={
        'doc': 'maximum ICP iterations (per schedule level)', 'range': (1, 10000)})
    translation_tol: float = field(default=1.0e-5, metadata={
        'doc': 'stop when the update translates less than this [m]', 'range': (0.0, None)})
    rotation_tol: float = field(default=1.0e-5, metadata={
        'doc': 'stop when the update rotates less than this [rad]', 'range': (0.0, None)})
    relative_error_tol: float = field(default=0.0, metadata={
        'doc': 'stop when the error changes relatively by less than this (0 disables)',
        'range': (0.0, 1.0)})


@dataclass(frozen=True)
class FeaturesConfig:
    """Local surface features: normals, curvature and covariances from k neighbours."""

    k_neighbors: int = field(default=10, metadata={
        'doc': 'neighbours for normals, curvature and covariances', 'range': (3, 200)})
    covariance_epsilon: float = field(default=1.0e-3, metadata={
        'doc': 'plane_to_plane: covariance eigenvalue ratio along the normal (Segal 2009)',
        'range': (1.0e-6, 1.0)})
    viewpoint_x: float = field(default=0.0, metadata={'doc': 'normals face this viewpoint x [m]'})
    viewpoint_y: float = field(default=0.0, metadata={'doc': 'normals face this viewpoint y [m]'})
    viewpoint_z: float = field(default=0.0, metadata={'doc': 'normals face this viewpoint z [m]'})


@dataclass(frozen=True)
class ScheduleConfig:
    """Coarse-to-fine schedule: each level scales the voxel size and distance gates."""

    scales: Tuple[float, ...] = field(default=(1.0,), metadata={
        'doc': 'per-level multipliers of sampling.voxel.voxel_size and distance gates, '
               'coarse first, e.g. [4.0, 2.0, 1.0]'})

    def __post_init__(self) -> None:
        if not self.scales or any(s <= 0 for s in self.scales):
            raise ValueError(f'schedule.scales must be positive numbers, got {self.scales!r}')


_SECTION_TYPES = {'convergence': ConvergenceCriteria, 'features': FeaturesConfig,
                  'schedule': ScheduleConfig}
_DOF = ('full', 'planar')
_APPLY_TO = ('source', 'target', 'both')


class RegistrationConfig:
    """
    The complete ICP configuration.

    Build with :func:`default_config`, ``from_dict`` or :func:`load_config`; change with
    :meth:`updated` (nested dict) or :meth:`with_overrides` (flat dotted names).
    """

    def __init__(self) -> None:
        self.sampling = StageConfig('sampling', sampling.SAMPLERS, 'voxel')
        self.sampling_apply_to = 'both'
        self.matching = StageConfig('matching', matching.MATCHERS, 'closest_point')
        self.weighting = StageConfig('weighting', weighting.WEIGHTERS, 'constant')
        self.rejection = StageConfig('rejection', rejection.REJECTORS, ('max_distance',),
                                     multiple=True)
        self.metric = 'point_to_plane'
        self.solver = 'gauss_newton'
        self.dof = 'full'
        self.convergence = ConvergenceCriteria()
        self.features = FeaturesConfig()
        self.schedule = ScheduleConfig()
        self._metrics = metrics.METRICS
        self._solvers = solvers.SOLVERS

    # ----------------------------------------------------------------- validation
    def validate(self) -> 'RegistrationConfig':
        """Check names and cross-stage compatibility; raise ConfigError naming choices."""
        metric_cls = self._metrics.get(self.metric)
        self._solvers.get(self.solver)
        if self.solver not in metric_cls.solvers:
            raise ConfigError(
                f'metric {self.metric} supports solvers {", ".join(sorted(metric_cls.solvers))}'
                f', got {self.solver}')
        if self.dof not in _DOF:
            raise ConfigError(f'dof must be one of {", ".join(_DOF)}, got {self.dof!r}')
        if self.sampling_apply_to not in _APPLY_TO:
            raise ConfigError(f'sampling.apply_to must be one of {", ".join(_APPLY_TO)}, '
                              f'got {self.sampling_apply_to!r}')
        if self.dof == 'planar' and not getattr(self._solvers.get(self.solver), 'planar', False):
            planar = [n for n in self._solvers.names()
                      if getattr(self._solvers.get(n), 'planar', False)
                      and n in metric_cls.solvers]
            raise ConfigError(f'dof planar needs one of solvers {", ".join(planar)}, '
                              f'got {self.solver}')
        return self

    # ----------------------------------------------------------------- schema
    def specs(self) -> List[ParamSpec]:
        """Every flat parameter with type, default, doc and range (ROS declarations)."""
        out = self.sampling.specs()
        out.insert(1, ParamSpec('sampling.apply_to', str, self.sampling_apply_to,
                                'sample the source, the target or both', choices=_APPLY_TO))
        out += self.matching.specs() + self.weighting.specs() + self.rejection.specs()
        out.append(ParamSpec('metric', str, self.metric,
                             f'error metric: {", ".join(self._metrics.names())}',
                             choices=tuple(self._metrics.names())))
        out.append(ParamSpec('solver', str, self.solver,
                             f'minimiser: {", ".join(self._solvers.names())}',
                             choices=tuple(self._solvers.names())))
        out.append(ParamSpec('dof', str, self.dof, 'full (6-DoF) or planar (x, y, yaw)',
                             choices=_DOF))
        for sec in _SECTION_TYPES:
            out += section_specs(sec, getattr(self, sec))
        return out

    def to_dict(self) -> Dict[str, Any]:
        """Nested plain dict (the YAML form)."""
        samp = self.sampling.to_dict()
        samp = {'method': samp.pop('method'), 'apply_to': self.sampling_apply_to, **samp}
        d: Dict[str, Any] = {'sampling': samp, 'matching': self.matching.to_dict(),
                             'weighting': self.weighting.to_dict(),
                             'rejection': self.rejection.to_dict(),
                             'metric': self.metric, 'solver': self.solver, 'dof': self.dof}
        for sec in _SECTION_TYPES:
            d[sec] = section_dict(getattr(self, sec))
        return d

    def flatten(self) -> Dict[str, Any]:
        """Flat ``{'dotted.name': value}`` view, the ROS parameter names."""
        return {s.name: plain_value(s.default) for s in self.specs()}

    # ----------------------------------------------------------------- updates
    def updated(self, nested: Dict[str, Any]) -> 'RegistrationConfig':
        """Return a copy with a nested dict (YAML form) applied; validates the result."""
        if not isinstance(nested, dict):
            raise ConfigError(f'configuration must be a mapping, got {type(nested).__name__}')
        new = copy.copy(self)
        for key, value in nested.items():
            if key in ('sampling', 'matching', 'weighting', 'rejection'):
                if not isinstance(value, dict):
                    raise ConfigError(f'{key} must be a mapping, got {value!r}')
                value = dict(value)
                if key == 'sampling' and 'apply_to' in value:
                    new.sampling_apply_to = coerce_value(
                        'sampling.apply_to', value.pop('apply_to'), str)
                setattr(new, key, getattr(new, key).updated(value))
            elif key in ('metric', 'solver', 'dof'):
                if isinstance(value, dict) and set(value) == {'method'}:
                    value = value['method']
                setattr(new, key, coerce_value(key, value, str, None))
            elif key in _SECTION_TYPES:
                setattr(new, key, replace_section(key, getattr(new, key), value))
            else:
                raise ConfigError(
                    f'unknown configuration key {key!r}; known: sampling, matching, weighting, '
                    f'rejection, metric, solver, dof, {", ".join(_SECTION_TYPES)}')
        return new.validate()

    def with_overrides(self, flat: Dict[str, Any]) -> 'RegistrationConfig':
        """Return a copy with flat dotted-name overrides (CLI ``--set``, ROS parameters)."""
        return self.updated(unflatten(flat))

    @classmethod
    def from_dict(cls, nested: Dict[str, Any]) -> 'RegistrationConfig':
        return cls().updated(nested)

    def __repr__(self) -> str:
        return (f'RegistrationConfig(sampling={self.sampling.method}, '
                f'matching={self.matching.method}, weighting={self.weighting.method}, '
                f'rejection={list(self.rejection.method)}, metric={self.metric}, '
                f'solver={self.solver}, dof={self.dof}, scales={list(self.schedule.scales)})')


def flatten(nested: Dict[str, Any], prefix: str = '') -> Dict[str, Any]:
    """Flatten nested mappings to dotted keys: ``{'a': {'b': 1}}`` -> ``{'a.b': 1}``."""
    out: Dict[str, Any] = {}
    for k, v in nested.items():
        if isinstance(v, dict):
            out.update(flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def unflatten(flat: Dict[str, Any]) -> Dict[str, Any]:
    """``{'a.b.c': 1}`` -> ``{'a': {'b': {'c': 1}}}``."""
    out: Dict[str, Any] = {}
    for k, v in flat.items():
        parts = k.split('.')
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f'key {k!r} conflicts with {p!r} set to a value')
            node = nxt
        node[parts[-1]] = v
    return out


# --------------------------------------------------------------------------- presets
#: The registration preset used when none is named (:func:`load_config`, ``rangereg align``,
#: ``Registration()``): ``config/default.yaml``. Not :func:`default_config` (the schema's own
#: values, no file) and not the node's preset (``odometry.NODE_DEFAULT_PRESET``).
DEFAULT_PRESET = 'default'


def config_dirs() -> List[Path]:
    """Folders searched for presets: the source tree, then installed share folders."""
    dirs = [Path(__file__).resolve().parent.parent.parent / 'config']
    env = os.environ.get('AMENT_PREFIX_PATH', '')
    for prefix in [p for p in env.split(os.pathsep) if p]:
        dirs.append(Path(prefix) / 'share' / 'rangereg_ros' / 'config')
    dirs.append(Path(sys.prefix) / 'share' / 'rangereg_ros' / 'config')
    return [d for d in dirs if d.is_dir()]


def preset_names() -> List[str]:
    """Names of the shipped presets (``config/*.yaml`` except the node files ``node_*``)."""
    return sorted({p.stem for d in config_dirs() for p in d.glob('*.yaml')
                   if not p.stem.startswith('node_')})


def resolve_preset(preset_or_path: Optional[str] = None) -> Path:
    """
    Return the YAML file of a preset name or path; raise ConfigError when there is none.

    None or '' means :data:`DEFAULT_PRESET`. A name ending in ``.yaml``/``.yml`` or naming an
    existing file is a path (``~`` expanded); any other name is looked up as
    ``<name>.yaml`` in :func:`config_dirs`, in order. The one lookup of the core
    (:func:`load_config`), the node and ``rangereg odometry``.
    """
    name = preset_or_path or DEFAULT_PRESET
    path = Path(name).expanduser()
    if path.suffix in ('.yaml', '.yml') or path.exists():
        if not path.is_file():
            state = 'is not a file' if path.exists() else 'does not exist'
            raise ConfigError(f'configuration file {path} {state}')
        return path
    for d in config_dirs():
        cand = d / f'{name}.yaml'
        if cand.is_file():
            return cand
    raise ConfigError(f'unknown preset {name!r}; presets: {", ".join(preset_names()) or "none"}'
                      ' (or give a YAML file path)')


def read_yaml_config(path: Path) -> Dict[str, Any]:
    """Read a YAML file, unwrapping one ``<node or /**>: ros__parameters:`` level."""
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise ConfigError(f'cannot read configuration {path}: {err.strerror}') from None
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f'{path}: not valid YAML ({str(err).splitlines()[0]})') from None
    if not isinstance(data, dict):
        raise ConfigError(f'{path}: expected a mapping at the top level')
    if len(data) == 1:
        (only,) = data.values()
        if isinstance(only, dict) and 'ros__parameters' in only:
            data = only['ros__parameters'] or {}
    return data


def split_core_keys(params: Dict[str, Any]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """Split a nested dict into (core registration keys, everything else)."""
    core_keys = {'sampling', 'matching', 'weighting', 'rejection', 'metric', 'solver', 'dof',
                 *_SECTION_TYPES}
    return ({k: v for k, v in params.items() if k in core_keys},
            {k: v for k, v in params.items() if k not in core_keys})


def load_config(preset_or_path: Optional[str] = None,
                overrides: Optional[Dict[str, Any]] = None) -> RegistrationConfig:
    """
    Load a preset by name or a YAML file (:func:`resolve_preset`), then apply flat overrides.

    Keys outside the core schema (ROS-only keys such as ``reference``) are ignored here,
    so one file serves ``--params-file`` and the core.
    """
    core, _ = split_core_keys(read_yaml_config(resolve_preset(preset_or_path)))
    cfg = RegistrationConfig().updated(core)
    if overrides:
        cfg = cfg.with_overrides(overrides)
    return cfg


def default_config() -> RegistrationConfig:
    """
    Return the schema's built-in values: no preset is read.

    ``load_config()`` instead reads the ``default`` preset (:data:`DEFAULT_PRESET`), whose
    values differ; the node starts from its own preset (``odometry.NODE_DEFAULT_PRESET``).
    """
    return RegistrationConfig().validate()
