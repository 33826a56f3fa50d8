"""
The ``scan_aligner`` node's configuration schema as plain data (no ROS import).

The node's parameters are the registration core's (:class:`RegistrationConfig`), the
pipeline's (:class:`PipelineConfig`), the motion analysis' (:class:`MotionConfig`) and the
node's own (:data:`NODE_SPECS`), all with the same dotted names in YAML, ``--set`` and ROS.
:class:`ParameterSchema` holds them for one preset (whose values are the defaults) and turns
a set of flat values into validated :class:`Configs`; :func:`node_configs` is what the node
builds, for the offline tools. ``rangereg_ros.ros.parameters`` declares this schema as ROS
parameters.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from rangereg_ros.core.config import (default_config, DEFAULT_PRESET, flatten, ParamSpec,
                                      plain_value, read_yaml_config, RegistrationConfig,
                                      resolve_preset, section_specs, split_core_keys,
                                      unflatten)
from rangereg_ros.core.nonrigid import MotionConfig
from rangereg_ros.core.registry import check_value
from rangereg_ros.core.types import ConfigError

from .config import NODE_DEFAULT_PRESET, pipeline_keys, PipelineConfig

#: The node's own parameters (beside those of the core, the pipeline and the motion analysis).
NODE_SPECS: List[ParamSpec] = [
    ParamSpec('input', str, 'points', 'input message: points (sensor_msgs/PointCloud2 on '
              'topic points) or laser_scan (sensor_msgs/LaserScan on topic scan)',
              choices=('points', 'laser_scan')),
    ParamSpec('odom_frame', str, 'odom', 'frame of the published poses'),
    ParamSpec('sensor_frame', str, '', 'child frame used when a scan has an empty frame_id '
              '(empty: sensor)'),
    ParamSpec('qos.reliability', str, 'best_effort', 'input QoS reliability (sensor data QoS '
              'is best_effort)', choices=('best_effort', 'reliable')),
    ParamSpec('qos.depth', int, 5, 'input QoS history depth', range=(1, 1000)),
    ParamSpec('max_pending', int, 2, 'scans that may wait for the aligner; when one more '
              'arrives the oldest waiting scan is skipped (1: only the newest waits, lowest '
              'latency; 2 rides out one slow scan without a loss)', range=(1, 100)),
    ParamSpec('python.switch_interval', float, 0.0002, 'Python thread switch interval of '
              'the node process [s] (sys.setswitchinterval; Python\'s default 0.005 lets the '
              'executor threads hold the aligner back by 5 ms at each hand-over of the GIL)',
              range=(1e-6, 0.1)),
    ParamSpec('max_input_points', int, 2000000, 'larger clouds are dropped',
              range=(1, 100000000)),
    ParamSpec('path.max_length', int, 5000, 'poses kept in ~/path', range=(1, 10000000)),
    ParamSpec('save_map.path', str, 'rangereg_map.ply', 'PLY file written by ~/save_map'),
    ParamSpec('initial_guess.topic', str, '', 'nav_msgs/Odometry topic (e.g. wheel odometry) '
              'whose increments replace the motion prior; empty disables'),
    ParamSpec('initial_guess.sensor_in_base', list, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
              'sensor pose in the odometry child frame: x y z [m] roll pitch yaw [rad]',
              element_type=float),
    ParamSpec('initial_guess.max_age', float, 0.5, 'odometry older than this at the scan '
              'stamp is ignored [s]', range=(0.0, 3600.0)),
    ParamSpec('diagnostics.period', float, 1.0, 'minimum seconds between /diagnostics '
              'messages (0: every scan)', range=(0.0, 3600.0)),
    ParamSpec('diagnostics.warn_rmse', float, 0.2, 'WARN above this inlier RMSE [m]',
              range=(0.0, None)),
    ParamSpec('diagnostics.error_rmse', float, 1.0, 'ERROR above this inlier RMSE [m]',
              range=(0.0, None)),
    ParamSpec('diagnostics.warn_fitness', float, 0.5, 'WARN below this inlier fraction',
              range=(0.0, 1.0)),
    ParamSpec('diagnostics.error_fitness', float, 0.2, 'ERROR below this inlier fraction',
              range=(0.0, 1.0)),
    ParamSpec('crosscheck.kiss_icp', bool, False, 'run kiss-icp on the same scans and publish '
              '~/crosscheck/pose and ~/crosscheck/deviation'),
    ParamSpec('crosscheck.threshold', float, 0.5, 'diagnostics WARN when kiss-icp and this '
              'node disagree by more than this [m]', range=(0.0, None)),
    ParamSpec('crosscheck.voxel_size', float, 0.0, 'kiss-icp voxel size [m] (0: kiss-icp '
              'default, max_range / 100)', range=(0.0, 100.0)),
    ParamSpec('motion.reference', str, 'previous', '~/analyze_motion analyses the motion '
              'from the previous scan (previous) or the reference model (model) to the '
              'latest scan', choices=('previous', 'model')),
    ParamSpec('motion.max_markers', int, 500, 'arrows in ~/motion_markers',
              range=(1, 100000)),
    ParamSpec('motion.max_points', int, 5000, 'each surface is thinned to at most this '
              'many points (evenly spaced rows) before the analysis', range=(10, 10000000)),
    # frames and TF (REP 105)
    ParamSpec('base_frame', str, 'base_link', 'robot frame whose pose is published '
              '(odom -> base_frame on /tf, ~/odometry child frame); the sensor pose in it '
              'comes from /tf_static (empty: publish the scan frame itself)'),
    ParamSpec('map_frame', str, 'map', 'frame of the prior map with reference: model '
              '(/initialpose must be in it; the node publishes map -> odom)'),
    ParamSpec('publish_tf', bool, True, 'publish odom -> base_frame (and map -> odom with '
              'reference: model) on /tf'),
    ParamSpec('invert_tf', bool, False, 'publish the inverses (base_frame -> odom, odom -> '
              'map), for trees where another node owns the parent of base_frame'),
    ParamSpec('extrinsic.timeout', float, 1.0, 'seconds the first scan waits for '
              'base_frame -> scan frame on /tf_static before identity is used (one warning '
              'names the pair)', range=(0.0, 3600.0)),
    ParamSpec('covariance.min_variance', float, 1e-6, 'floor of every published pose '
              'variance [m^2, rad^2] (the twist floor is this over the scan interval '
              'squared)', range=(0.0, None)),
    ParamSpec('visualization.local_map_period', float, 1.0, 'minimum seconds between '
              '~/local_map messages (built only while subscribed; 0: every scan)',
              range=(0.0, 3600.0)),
]

#: Node parameters fixed at start-up (the subscriptions depend on them).
READ_ONLY = ('input', 'qos.reliability', 'qos.depth', 'initial_guess.topic',
             'python.switch_interval')


@dataclass
class Configs:
    """Everything one set of parameter values means."""

    registration: RegistrationConfig
    pipeline: PipelineConfig
    motion: MotionConfig
    node: Dict[str, Any]        # node-level values by dotted name


def _merged(base: Dict[str, Any], top: Dict[str, Any]) -> Dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) \
            else v
    return out


def preset_values(path, _seen: Tuple[str, ...] = ()) -> Dict[str, Any]:
    """
    Read a preset or node parameter file, resolving its own ``preset:`` key.

    A node parameter file (``config/node_laser_2d.yaml``) names the registration preset it
    builds on with ``preset: planar_2d``, as the node's ``preset`` parameter does; the named
    preset's values are the base and the file's other values override them, so that the
    offline tools and the node read such a file alike.
    """
    values = read_yaml_config(path)
    base_name = values.pop('preset', None)
    if base_name is None:
        return values
    if not isinstance(base_name, str) or not base_name:
        raise ConfigError(f'{path}: preset must be a preset name or YAML path, got '
                          f'{base_name!r}')
    base_path = resolve_preset(base_name)
    key = str(Path(base_path).resolve())
    if key in _seen or key == str(Path(path).resolve()):
        raise ConfigError(f'{path}: preset {base_name!r} refers back to itself')
    return _merged(preset_values(base_path, _seen + (key,)), values)


class ParameterSchema:
    """
    The node's full parameter set for one preset: specs, defaults and validation.

    Parameters
    ----------
    preset : str
        Preset name (``config/<name>.yaml``) or YAML path, found by
        :func:`rangereg_ros.core.config.resolve_preset` ('' is the ``default`` preset).
    node_specs : sequence of ParamSpec, optional
        The node's own (ROS-only) parameters; :data:`NODE_SPECS` when not given.

    """

    def __init__(self, preset: str, node_specs: Optional[Sequence[ParamSpec]] = None) -> None:
        node_specs = NODE_SPECS if node_specs is None else node_specs
        self.preset = preset or DEFAULT_PRESET
        self.path = resolve_preset(preset)
        core, rest = split_core_keys(preset_values(self.path))
        reg = default_config().updated(core)
        pkeys = set(pipeline_keys())
        pipe = PipelineConfig().updated({k: v for k, v in rest.items() if k in pkeys})
        node_defaults = {s.name: s.default for s in node_specs}
        motion_values: Dict[str, Any] = {}
        self.unknown_preset_keys: List[str] = []
        for k, v in flatten({k: v for k, v in rest.items() if k not in pkeys}).items():
            if k in node_defaults:          # node keys first: motion.reference is the node's
                node_defaults[k] = v
            elif k.startswith('motion.'):
                motion_values[k] = v
            else:
                self.unknown_preset_keys.append(k)
        motion = MotionConfig().with_overrides(motion_values)
        self.core_specs = reg.specs()
        self.pipeline_specs = pipe.specs()
        self.motion_specs = section_specs('motion', motion)
        self.node_specs = [dataclasses.replace(s, default=node_defaults[s.name])
                           for s in node_specs]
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
        """Flat ``{name: default}`` of every parameter (the preset's values)."""
        return {s.name: plain_value(s.default) for s in self.specs}

    def build(self, values: Dict[str, Any]) -> Configs:
        """Build validated configurations from flat values; ConfigError names the bad value."""
        reg_vals = {k: plain_value(v) for k, v in values.items() if k in self._core_names}
        pipe_vals = {k: plain_value(v) for k, v in values.items() if k in self._pipe_names}
        motion_vals = {k: plain_value(v) for k, v in values.items() if k in self._motion_names}
        node_vals = {k: plain_value(v) for k, v in values.items() if k in self._node_names}
        reg = default_config().updated(unflatten(reg_vals))
        pipe = PipelineConfig().with_overrides(pipe_vals)
        motion = MotionConfig().with_overrides(motion_vals)
        for name, value in node_vals.items():
            spec = self.by_name[name]
            check_value(name, value, spec.range, spec.choices)
        return Configs(reg, pipe, motion, node_vals)


def node_configs(preset: Optional[str] = None,
                 overrides: Optional[Dict[str, Any]] = None) -> Configs:
    """
    Build the :class:`Configs` the node builds for ``preset`` and flat ``overrides``.

    ``preset`` defaults to the node's (:data:`NODE_DEFAULT_PRESET`); an unknown override name
    raises ConfigError suggesting parameters with the same last part.
    """
    schema = ParameterSchema(preset or NODE_DEFAULT_PRESET)
    values = schema.defaults()
    for k, v in (overrides or {}).items():
        if k not in schema.by_name:
            close = [n for n in schema.by_name if n.endswith(k.split('.')[-1])][:5]
            hint = f' (did you mean {", ".join(close)}?)' if close else ''
            raise ConfigError(f'unknown parameter {k!r}{hint}')
        values[k] = v
    return schema.build(values)
