"""
The odometry pipeline's configuration: reference, filters, motion prior, local map bounds.

Plain data (no ROS); the node declares every field as a ROS parameter with the same dotted
name, and ``rangereg odometry --set`` takes the same names. Parsing and checks are the core's
section helpers (:func:`rangereg_ros.core.config.replace_section`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, List, Tuple

import numpy as np

from rangereg_ros.core.config import (ParamSpec, plain_value, replace_section, section_dict,
                                      section_specs, unflatten)

REFERENCES = ('previous', 'local_map', 'model')
MOTION_PRIORS = ('auto', 'constant_velocity', 'constant_increment', 'none')
DESKEW_MODES = ('auto', 'true', 'false')
DESKEW_STAMPS = ('auto', 'start', 'end')


class DeskewMode(str):
    """
    The ``deskew`` value, 'auto', 'true' or 'false', with the configured time field.

    A string, so it is declared, compared and printed as one; truthy unless 'false', so code
    written for the former bool (``with_times=config.deskew``) reads "times may be used".
    ``time_field`` carries ``deskew_time_field`` to the decoders that take this value
    (:func:`rangereg_ros.messages.cloud_to_points`).
    """

    time_field: str = ''

    def __bool__(self) -> bool:
        return str.__ne__(self, 'false')


def deskew_text(value: Any) -> Any:
    """Bools and bool-like strings (YAML, ``--set``, ROS) -> 'true' / 'false'; 'auto' kept."""
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, str):
        low = value.strip().lower()
        return {'1': 'true', '0': 'false'}.get(low, low)
    return value


#: The registration preset of the node and of ``rangereg odometry`` when no ``preset`` is
#: given (``config/lidar_odometry.yaml``; bench/odometry.py compares it with ``default``).
#: Not the core's ``DEFAULT_PRESET`` ('default', used by ``load_config()``/``rangereg align``)
#: and not ``config/node_default.yaml``, the node's parameter file that selects this preset.
NODE_DEFAULT_PRESET = 'lidar_odometry'
#: The registration preset for 2-D laser scans (LaserScan topics, CARMEN logs) when none is
#: given; it also carries the 2-D pipeline's local map, range and motion-prior settings.
LASER_PRESET = 'planar_2d'


@dataclass(frozen=True)
class LocalMapConfig:
    """The bounded voxel map of recent aligned scans (``reference: local_map``)."""

    voxel_size: float = field(default=1.0, metadata={
        'doc': 'local map voxel edge [m]; each voxel keeps at most points_per_voxel points',
        'range': (1.0e-3, 100.0)})
    points_per_voxel: int = field(default=20, metadata={
        'doc': 'maximum points stored per map voxel', 'range': (1, 1000)})
    max_points: int = field(default=300000, metadata={
        'doc': 'maximum points in the map; the oldest are dropped beyond it',
        'range': (100, 100000000)})
    max_range: float = field(default=100.0, metadata={
        'doc': 'map points farther than this from the current sensor position are dropped [m]',
        'range': (0.1, 10000.0)})
    max_travel: float = field(default=0.0, metadata={
        'doc': 'map points inserted more than this length of trajectory ago are dropped [m] '
               '(0: never): a robot that comes back to a place after a loop registers against '
               'what it saw lately, not against its first pass there, which carries the drift '
               'of the whole loop',
        'range': (0.0, 1.0e6)})
    lazy_features: bool = field(default=False, metadata={
        'doc': 'compute a map point\'s surface features when a registration first reads them '
               '(a scan matched to it), not when it enters the map: many map points are never '
               'matched; false: at insertion (off the scan path with a deferred update)'})
    insert_fraction: float = field(default=0.5, metadata={
        'doc': 'a scan is thinned to one point per (fraction x voxel_size) cell before insertion',
        'range': (0.01, 1.0)})
    rebuild_fraction: float = field(default=0.1, metadata={
        'doc': 'a target rebuilt from the map (a sampled target, the planar pipeline) is '
               'rebuilt when the points added or removed since its last build exceed this '
               'fraction of it; the incremental LiDAR map is searched in place (never '
               'rebuilt) and shows each scan at once unless the scan was degenerate, which '
               'waits for this fraction of changes; 0: every scan at once',
        'range': (0.0, 1.0)})


@dataclass(frozen=True)
class DegeneracyConfig:
    """
    Degenerate scenes (corridors, tunnels): the motion prior where a scan constrains nothing.

    Per scan, the registration's covariance is moved to the scan's centroid and the rotation
    marginalised; a translation direction whose information is ``ratio`` times below the
    best-constrained direction's takes its component of the pose increment from the
    prediction (solution remapping, Zhang, Kaess and Singh, ICRA 2016): not at all up to
    ``ratio = threshold / 2``, half at ``threshold``, wholly from ``2 threshold`` on
    (log-linear between, so that a direction that comes and goes does not switch the pose).
    A direction that took all of it keeps doing so while it stays (within 30 degrees) and its
    ratio stays at or above ``hold x threshold`` (hysteresis: one corridor's ratio varies 3x
    from scan to scan with the noise of a few normals, and each partial share lost that part
    of the motion for good, since the constant-velocity prior carries it on).

    Off (0) by default for 3-D: the ratio does not tell a tunnel from a street canyon with
    few features (bench/node_throughput.py's canyon reached 83-150, test_degeneracy's square
    tunnel 43-159), and on the canyon, where ICP is right, remapping to the constant-velocity
    prior froze the velocity's first error into the trajectory: 93 m lost over 120 m, against
    a few centimetres without it. 50 suits tunnels and mines, best with wheel odometry as the
    prior (``initial_guess.topic``); ``planar_2d`` sets 20 (2-D corridors).
    """

    threshold: float = field(default=0.0, metadata={
        'doc': 'information ratio (best / weakest translation direction, rotation marginalised) '
               'at which the pose takes half of its motion along the weak direction from the '
               'motion prior; none below threshold/2, all of it from 2 x threshold (and then '
               'while the ratio stays above hold x threshold); 0 disables '
               '(the 3-D default: a street canyon can score as high as a tunnel; 50 for '
               'tunnels, planar_2d uses 20)',
        'range': (0.0, 1.0e12)})
    hold: float = field(default=0.5, metadata={
        'doc': 'a direction that took all of its motion from the prior keeps doing so while '
               'its ratio stays at or above hold x threshold (0.5: tunnels, whose ratio '
               'varies 3x; planar_2d uses 1, since held directions cost laser-alone runs on '
               'real logs); 2 turns the hysteresis off',
        'range': (0.25, 2.0)})

    def __post_init__(self) -> None:
        if 0.0 < self.threshold < 2.0:
            raise ValueError(f'degeneracy.threshold must be 0 (off) or at least 2, got '
                             f'{self.threshold}')


CORRELATIVE_MODES = ('off', 'suspect', 'always')


@dataclass(frozen=True)
class CorrelativeConfig:
    """
    Correlative scan matching (Olson, ICRA 2009) for planar scans the ICP may have lost.

    An exhaustive search of (x, y, theta) around the prediction on a likelihood table of the
    local map (:mod:`rangereg_ros.core.correlative`), then ICP from the best pose found; the
    result with the higher likelihood score less the motion-prior penalty (ICP from the
    prediction, from rest, from the correlative pose) is kept, another than the prediction's
    only when higher by ``min_gain``. ``suspect``: when the prediction's fit fails or is
    ``motion_prior_retry`` times worse than usual, or its score is below ``min_score``;
    ``always``: every scan. Planar registration (``dof: planar``) only.
    """

    mode: str = field(default='off', metadata={
        'doc': 'off, suspect (scans whose ICP fit from the prediction is suspect) or always',
        'choices': CORRELATIVE_MODES})
    linear_window: float = field(default=0.3, metadata={
        'doc': 'half-width of the search in x and y around the prediction [m]',
        'range': (0.0, 20.0)})
    angular_window_deg: float = field(default=12.0, metadata={
        'doc': 'half-width of the search in yaw around the prediction [deg]',
        'range': (0.0, 180.0)})
    window_speed: float = field(default=1.0, metadata={
        'doc': 'without an external guess (wheel odometry), the linear window grows to this '
               'speed times the time since the last scan when that is wider (a gap in the '
               'stream, a log of keyframes), up to window_max [m/s]; 0: fixed',
        'range': (0.0, 100.0)})
    window_turn_rate_deg: float = field(default=45.0, metadata={
        'doc': 'the same for the yaw window, up to angular_window_max_deg [deg/s]; 0: fixed',
        'range': (0.0, 3600.0)})
    window_max: float = field(default=2.0, metadata={
        'doc': 'largest linear half-width the window grows to [m] (the search\'s memory '
               'grows with its square)', 'range': (0.0, 20.0)})
    angular_window_max_deg: float = field(default=90.0, metadata={
        'doc': 'largest yaw half-width the window grows to [deg]', 'range': (0.0, 180.0)})
    angular_step_deg: float = field(default=0.5, metadata={
        'doc': 'yaw step of the search lattice [deg] (x, y step: resolution)',
        'range': (0.01, 10.0)})
    include_rest: bool = field(default=True, metadata={
        'doc': 'widen the window to contain the last pose too (a spin or a drive that '
               'stopped, as well as one that goes on)'})
    resolution: float = field(default=0.05, metadata={
        'doc': 'cell edge of the likelihood table [m]', 'range': (0.005, 1.0)})
    sigma: float = field(default=0.1, metadata={
        'doc': 'standard deviation of a scan point around the map [m] (table: '
               'exp(-d^2 / 2 sigma^2), 0 beyond 3 sigma)', 'range': (0.001, 5.0)})
    coarse_factor: int = field(default=8, metadata={
        'doc': 'fine cells per coarse cell of the branch-and-bound search (1: flat search)',
        'range': (1, 64)})
    max_points: int = field(default=200, metadata={
        'doc': 'scan points (evenly strided) the search scores', 'range': (10, 100000)})
    min_gain: float = field(default=0.01, metadata={
        'doc': 'another alignment replaces the one from the prediction only when its mean '
               'likelihood is higher by at least this (0..1)', 'range': (0.0, 1.0)})
    prior_weight: float = field(default=0.05, metadata={
        'doc': 'an alignment\'s score loses weight x ((d / linear_window)^2 + (dyaw / '
               'angular_window)^2), d and dyaw from the prediction (or the last pose, when '
               'nearer and include_rest): the motion prior of the comparison',
        'range': (0.0, 10.0)})
    min_score: float = field(default=0.0, metadata={
        'doc': 'suspect mode: also search when the ICP pose scores below this mean '
               'likelihood (0..1); 0: the RMSE test alone', 'range': (0.0, 1.0)})


@dataclass(frozen=True)
class PipelineConfig:
    """Keys of the odometry pipeline that are not part of the registration core."""

    reference: str = field(default='local_map', metadata={
        'doc': 'align each scan to: previous (scan to scan), local_map (bounded map of recent '
               'aligned scans) or model (a fixed model file, model_path)',
        'choices': REFERENCES})
    model_path: str = field(default='', metadata={
        'doc': 'model file for reference=model (point cloud or mesh, any format the core reads)'})
    min_range: float = field(default=0.0, metadata={
        'doc': 'drop points closer than this to the sensor [m]', 'range': (0.0, 10000.0)})
    max_range: float = field(default=100.0, metadata={
        'doc': 'drop points farther than this from the sensor [m]', 'range': (0.0, 10000.0)})
    min_points: int = field(default=10, metadata={
        'doc': 'scans with fewer valid points after filtering are rejected',
        'range': (3, 100000000)})
    min_spread: float = field(default=1.0e-3, metadata={
        'doc': 'scans whose second principal spread is below this are rejected as collinear '
               'or identical points [m]', 'range': (0.0, 1000.0)})
    motion_prior: str = field(default='auto', metadata={
        'doc': 'initial guess for each scan: constant_velocity (last motion, scaled by the '
               'stamp interval), constant_increment (last motion once per scan, whatever the '
               'stamps say: for logs whose stamps jitter), none (last pose) or auto '
               '(constant_increment while at least 2 of the last 50 stamp intervals differ '
               'from the one before by more than 2.5x, as logged stamps that bunch do; '
               'constant_velocity otherwise, which also bridges a dropped scan)',
        'choices': MOTION_PRIORS})
    motion_prior_retry: float = field(default=0.0, metadata={
        'doc': 'when a scan fails to register from the prediction, or its inlier RMSE exceeds '
               'this many times the median of the last 20 scans, register it again from the '
               'last pose (no motion) and keep the better fit; 0 disables',
        'range': (0.0, 100.0)})
    deskew: str = field(default='auto', metadata={
        'doc': 'undo the motion during each sweep with per-point times under constant '
               'velocity: auto (when the scans carry times), true (warn when they do not) '
               'or false; true/false also as bools', 'choices': DESKEW_MODES})
    deskew_stamp: str = field(default='auto', metadata={
        'doc': 'per-point times: auto (relative to the header stamp, or absolute, as the '
               'values tell), start or end (relative to the first or last point, which the '
               'header stamp is)', 'choices': DESKEW_STAMPS})
    deskew_time_field: str = field(default='', metadata={
        'doc': 'PointCloud2 field with the per-point times (empty: the first of t, time, '
               'timestamp, stamps, offset_time)'})
    initial_pose: Tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), metadata={
        'doc': 'pose of the first scan in the odom (or model) frame: x y z [m] roll pitch yaw '
               '[rad]'})
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig)   # nested section
    degeneracy: DegeneracyConfig = field(default_factory=DegeneracyConfig)   # nested section
    correlative: CorrelativeConfig = field(default_factory=CorrelativeConfig)   # nested section

    def __post_init__(self) -> None:
        mode = DeskewMode(deskew_text(self.deskew))
        mode.time_field = str(self.deskew_time_field)
        object.__setattr__(self, 'deskew', mode)
        if len(self.initial_pose) != 6:
            raise ValueError(f'initial_pose needs 6 numbers (x y z roll pitch yaw), got '
                             f'{list(self.initial_pose)}')
        if self.max_range <= self.min_range:
            raise ValueError(f'max_range ({self.max_range}) must exceed min_range '
                             f'({self.min_range})')

    # ------------------------------------------------------------------ schema
    def specs(self) -> List[ParamSpec]:
        """Every flat parameter (dotted names) with type, default, doc and range."""
        return section_specs('', self)

    def flatten(self) -> Dict[str, Any]:
        """Flat ``{'dotted.name': value}`` view (lists, not tuples)."""
        return {s.name: plain_value(s.default) for s in self.specs()}

    def updated(self, nested: Dict[str, Any]) -> 'PipelineConfig':
        """Return a validated copy with a nested dict (the YAML form) applied."""
        if isinstance(nested, dict) and 'deskew' in nested:
            nested = {**nested, 'deskew': deskew_text(nested['deskew'])}
        return replace_section('', self, nested, title='pipeline')

    def with_overrides(self, flat: Dict[str, Any]) -> 'PipelineConfig':
        """Return a validated copy with flat dotted-name overrides applied."""
        return self.updated(unflatten(flat))

    @classmethod
    def from_dict(cls, nested: Dict[str, Any]) -> 'PipelineConfig':
        return cls().updated(nested)

    def to_dict(self) -> Dict[str, Any]:
        """Nested plain dict (the YAML form)."""
        return section_dict(self)


def pipeline_keys() -> Tuple[str, ...]:
    """Top-level YAML keys that belong to :class:`PipelineConfig`."""
    return tuple(f.name for f in dataclasses.fields(PipelineConfig))
