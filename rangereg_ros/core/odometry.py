"""
The per-scan odometry pipeline shared by the ``scan_aligner`` node and ``rangereg odometry``.

One :class:`ScanPipeline` holds everything the node does with a scan, so that the offline tool
runs the same code path with the same parameters:

1. range filter (``min_range``/``max_range``) and removal of non-finite points;
2. rejection of degenerate scans (too few points, collinear or identical points) before any
   state is touched, so a bad scan leaves the pipeline exactly as it was;
3. optional deskewing with per-point times under a constant-velocity model;
4. prediction of the pose: constant-velocity motion prior (KISS-ICP, Vizzo et al., RA-L 2023,
   Sec. III-A), or an external guess (e.g. wheel odometry increments);
5. ICP with the core :class:`~rangereg_ros.core.icp.Registration` against the reference:
   the previous scan, a bounded local voxel map of recent aligned scans (KISS-ICP Sec. III-C),
   or a fixed model read from a file;
6. map update.

No ROS imports here: numpy, scipy and the core only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .config import _field_type, coerce_value, ParamSpec, RegistrationConfig, unflatten
from .geometry import invert, project_planar, se3_log, transform_points
from .types import ConfigError, RegistrationError, Transform

REFERENCES = ('previous', 'local_map', 'model')
MOTION_PRIORS = ('constant_velocity', 'none')


# --------------------------------------------------------------------------- configuration
#: The registration preset of the node and of ``rangereg odometry`` when none is given
#: (measured faster than ``default`` at no worse drift on LiDAR sequences: bench/odometry.py).
NODE_DEFAULT_PRESET = 'lidar_odometry'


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
    insert_fraction: float = field(default=0.5, metadata={
        'doc': 'a scan is thinned to one point per (fraction x voxel_size) cell before insertion',
        'range': (0.01, 1.0)})
    rebuild_fraction: float = field(default=0.1, metadata={
        'doc': 'the registration target (k-d tree, features) is rebuilt from the map when the '
               'points added or removed since the last rebuild exceed this fraction of it; '
               '0 rebuilds after every scan', 'range': (0.0, 1.0)})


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
    motion_prior: str = field(default='constant_velocity', metadata={
        'doc': 'initial guess for each scan: constant_velocity (last motion, scaled by the '
               'stamp interval) or none (last pose)', 'choices': MOTION_PRIORS})
    deskew: bool = field(default=False, metadata={
        'doc': 'undo motion during the sweep with per-point times (constant velocity)'})
    initial_pose: Tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), metadata={
        'doc': 'pose of the first scan in the odom (or model) frame: x y z [m] roll pitch yaw '
               '[rad]'})
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig,
                                      metadata={'section': True})

    def __post_init__(self) -> None:
        if len(self.initial_pose) != 6:
            raise ValueError(f'initial_pose needs 6 numbers (x y z roll pitch yaw), got '
                             f'{list(self.initial_pose)}')
        if self.max_range <= self.min_range:
            raise ValueError(f'max_range ({self.max_range}) must exceed min_range '
                             f'({self.min_range})')

    # ------------------------------------------------------------------ schema
    def specs(self) -> List[ParamSpec]:
        """Every flat parameter (dotted names) with type, default, doc and range."""
        out: List[ParamSpec] = []
        for obj, prefix in ((self, ''), (self.local_map, 'local_map.')):
            for f in dataclasses.fields(obj):
                if f.metadata.get('section'):
                    continue
                tp, elem = _field_type(type(obj), f)
                out.append(ParamSpec(
                    name=prefix + f.name, type=tp, default=getattr(obj, f.name),
                    doc=f.metadata.get('doc', ''), range=f.metadata.get('range'),
                    choices=tuple(f.metadata['choices']) if 'choices' in f.metadata else None,
                    element_type=elem))
        return out

    def flatten(self) -> Dict[str, Any]:
        """Flat ``{'dotted.name': value}`` view (lists, not tuples)."""
        return {s.name: list(s.default) if isinstance(s.default, tuple) else s.default
                for s in self.specs()}

    def updated(self, nested: Dict[str, Any]) -> 'PipelineConfig':
        """Return a validated copy with a nested dict (the YAML form) applied."""
        if not isinstance(nested, dict):
            raise ConfigError(f'pipeline configuration must be a mapping, got {nested!r}')
        nested = dict(nested)
        local = nested.pop('local_map', None)
        new_local = self.local_map
        if local is not None:
            if not isinstance(local, dict):
                raise ConfigError(f'local_map must be a mapping, got {local!r}')
            new_local = _replace(LocalMapConfig, self.local_map, local, 'local_map.')
        new = _replace(PipelineConfig, self, nested, '')
        return dataclasses.replace(new, local_map=new_local)

    def with_overrides(self, flat: Dict[str, Any]) -> 'PipelineConfig':
        """Return a validated copy with flat dotted-name overrides applied."""
        return self.updated(unflatten(flat))

    @classmethod
    def from_dict(cls, nested: Dict[str, Any]) -> 'PipelineConfig':
        return cls().updated(nested)

    def to_dict(self) -> Dict[str, Any]:
        d = {k: v for k, v in self.flatten().items() if not k.startswith('local_map.')}
        d['local_map'] = {k.split('.', 1)[1]: v for k, v in self.flatten().items()
                          if k.startswith('local_map.')}
        return d


def pipeline_keys() -> Tuple[str, ...]:
    """Top-level YAML keys that belong to :class:`PipelineConfig`."""
    return tuple(f.name for f in dataclasses.fields(PipelineConfig))


def _replace(cls: type, obj: Any, values: Dict[str, Any], prefix: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get('section')}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f'unknown parameter(s) {", ".join(prefix + u for u in unknown)}; '
                          f'known: {", ".join(prefix + n for n in sorted(names))}')
    kw = {}
    for k, v in values.items():
        tp, elem = _field_type(cls, names[k])
        kw[k] = coerce_value(prefix + k, v, tp, elem)
    try:
        new = dataclasses.replace(obj, **kw)
    except (TypeError, ValueError) as err:
        raise ConfigError(f'{prefix or "pipeline: "}{err}') from None
    for f in dataclasses.fields(new):
        if f.metadata.get('section'):
            continue
        rng, choices = f.metadata.get('range'), f.metadata.get('choices')
        value = getattr(new, f.name)
        if rng is not None:
            lo, hi = rng
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ConfigError(f'{prefix}{f.name} must be in [{lo}, {hi}], got {value!r}')
        if choices is not None and value not in choices:
            raise ConfigError(f'{prefix}{f.name} must be one of {", ".join(choices)}, '
                              f'got {value!r}')
    return new


# --------------------------------------------------------------------------- SE(3) helpers
def scale_motion(delta: Transform, s: float) -> Transform:
    """``exp(s log(delta))``: the same constant-velocity motion over ``s`` times the interval."""
    from .geometry import se3_exp
    if s == 1.0:
        return delta.copy()
    return se3_exp(s * se3_log(delta))


def pose_from_xyzrpy(values: Sequence[float]) -> Transform:
    """4x4 pose from x y z [m] roll pitch yaw [rad] (extrinsic x-y-z, i.e. R = Rz Ry Rx)."""
    from scipy.spatial.transform import Rotation
    x, y, z, roll, pitch, yaw = (float(v) for v in values)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [roll, pitch, yaw]).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def deskew_points(points: np.ndarray, times: np.ndarray, delta: Transform,
                  dt: float) -> np.ndarray:
    """
    Express points measured at ``stamp + times`` in the sensor frame at ``stamp``.

    Under constant velocity the sensor moves by ``delta`` (T_previous_current) per ``dt``
    seconds, so ``T_stamp_tau = exp((tau / dt) xi)`` with ``xi = log(delta)`` (the
    motion compensation of KISS-ICP, Vizzo et al. 2023, Sec. III-A, with the scan's own
    stamp as the reference time). The closed form of the SE(3) exponential is evaluated
    per point: ``R = I + a K + b K^2``, ``t = s v + b K v + c K^2 v`` with
    ``a = sin(s theta) / theta``, ``b = (1 - cos(s theta)) / theta^2``,
    ``c = (s theta - sin(s theta)) / theta^3``.
    """
    xi = se3_log(delta)
    w, v = xi[:3], xi[3:]
    s = np.asarray(times, dtype=np.float64) / dt
    theta = float(np.linalg.norm(w))
    if theta < 1e-9:
        a, b, c = s, 0.5 * s**2, s**3 / 6.0
    else:
        st = s * theta
        a = np.sin(st) / theta
        b = (1.0 - np.cos(st)) / theta**2
        c = (st - np.sin(st)) / theta**3
    Kp = np.cross(w, points)
    K2p = np.cross(w, Kp)
    Kv = np.cross(w, v)
    K2v = np.cross(w, Kv)
    return (points + a[:, None] * Kp + b[:, None] * K2p + s[:, None] * v
            + b[:, None] * Kv + c[:, None] * K2v)


def guess_from_increment(T_odom_sensor_last: Transform, T_w_base_last: Transform,
                         T_w_base_now: Transform,
                         T_base_sensor: Optional[Transform] = None) -> Transform:
    """
    Predict the pose from an external odometry increment (e.g. wheel odometry).

    The base moved by ``inc = T_w_base_last^-1 T_w_base_now``; the sensor, rigidly mounted at
    ``T_base_sensor``, moved by ``T_base_sensor^-1 inc T_base_sensor``.
    """
    inc = invert(T_w_base_last) @ T_w_base_now
    if T_base_sensor is not None:
        inc = invert(T_base_sensor) @ inc @ T_base_sensor
    return T_odom_sensor_last @ inc


# --------------------------------------------------------------------------- voxel map
_KEY_BITS = 21
_KEY_OFF = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 hash per point of its voxel (21 bits per axis, +-2^20 voxels)."""
    ijk = np.floor(points / voxel_size).astype(np.int64) + _KEY_OFF
    np.clip(ijk, 0, _KEY_MASK, out=ijk)
    return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]


def first_per_voxel(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Return the indices (sorted) of one point in each voxel."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    keys = voxel_keys(points, voxel_size)
    order = np.argsort(keys)            # not stable: any point may represent its voxel
    sk = keys[order]
    head = np.ones(sk.shape[0], dtype=bool)
    head[1:] = sk[1:] != sk[:-1]
    return np.sort(order[head])


def _rank_in_group(sorted_keys: np.ndarray) -> np.ndarray:
    """0, 1, 2 ... within each run of equal sorted keys."""
    n = sorted_keys.shape[0]
    head = np.ones(n, dtype=bool)
    head[1:] = sorted_keys[1:] != sorted_keys[:-1]
    return np.arange(n) - np.maximum.accumulate(np.where(head, np.arange(n), 0))


# columns of VoxelMap's per-point feature rows: normal, curvature, eigenvalues, covariance
_F_NORMAL, _F_CURV, _F_EVALS, _F_COV, _F_WIDTH = slice(0, 3), 3, slice(4, 7), slice(7, 16), 16


class VoxelMap:
    """
    Bounded voxel map of aligned scans (KISS-ICP, Vizzo et al. 2023, Sec. III-C).

    Each voxel keeps its first ``points_per_voxel`` points (points already in the map win,
    so the map is not overwritten by every new scan); points farther than ``max_range``
    from the latest sensor position are dropped, and beyond ``max_points`` the oldest go.
    Points are stored in insertion order.

    With ``keep_features`` the map also keeps local surface features (normal, curvature,
    neighbourhood covariance and its eigenvalues) per point, computed once, when the point
    has entered the map, from its k nearest map points (:meth:`compute_pending_features`),
    so that the registration target is not re-featured every scan: the plane-like GICP
    covariances (Segal, Haehnel and Thrun 2009, Sec. III.B) of a map point depend only on its
    neighbourhood, which changes little once the point is in the map.
    """

    def __init__(self, config: LocalMapConfig, keep_features: bool = False) -> None:
        self.config = config
        self.keep_features = keep_features
        self.clear()

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def clear(self) -> None:
        self.points = np.zeros((0, 3))
        self._keys = np.zeros(0, dtype=np.int64)
        self._feat = np.zeros((0, _F_WIDTH))
        self._pending = np.zeros(0, dtype=bool)

    def set_points(self, points: np.ndarray) -> None:
        """Replace the content (e.g. after reconfiguring); all features become pending."""
        self.clear()
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self._keys = voxel_keys(self.points, self.config.voxel_size)
        if self.keep_features:
            self._feat = np.zeros((self.points.shape[0], _F_WIDTH))
            self._pending = np.ones(self.points.shape[0], dtype=bool)

    def update(self, points_odom: np.ndarray, origin: np.ndarray,
               thinned: bool = False) -> Tuple[int, int]:
        """
        Insert aligned points (odom frame) seen from ``origin`` and apply the bounds.

        ``thinned``: the points are already one per (insert_fraction x voxel_size) cell.
        Returns (points added, points removed).
        """
        cfg = self.config
        new = points_odom if thinned else \
            points_odom[first_per_voxel(points_odom, cfg.insert_fraction * cfg.voxel_size)]
        new_keys = voxel_keys(new, cfg.voxel_size)
        # existing points keep their voxel; new ones fill what is left of points_per_voxel
        uniq, counts = np.unique(self._keys, return_counts=True)
        order = np.argsort(new_keys)
        sk = new_keys[order]
        if uniq.shape[0]:
            pos = np.minimum(np.searchsorted(uniq, sk), uniq.shape[0] - 1)
            have = np.where(uniq[pos] == sk, counts[pos], 0)
        else:
            have = np.zeros(sk.shape[0], dtype=np.int64)
        accept = np.zeros(new.shape[0], dtype=bool)
        accept[order] = have + _rank_in_group(sk) < cfg.points_per_voxel
        added = int(accept.sum())
        self.points = np.concatenate([self.points, new[accept]])
        self._keys = np.concatenate([self._keys, new_keys[accept]])
        if self.keep_features:
            self._feat = np.concatenate([self._feat, np.zeros((added, _F_WIDTH))])
            self._pending = np.concatenate([self._pending, np.ones(added, dtype=bool)])
        d = self.points - origin
        keep = np.einsum('ij,ij->i', d, d) <= cfg.max_range ** 2
        kept = np.flatnonzero(keep)
        if kept.shape[0] > cfg.max_points:         # the oldest go first
            keep[kept[:-cfg.max_points]] = False
        removed = int(keep.shape[0] - keep.sum())
        if removed:
            self.points, self._keys = self.points[keep], self._keys[keep]
            if self.keep_features:
                self._feat, self._pending = self._feat[keep], self._pending[keep]
        return added, removed

    @property
    def num_pending(self) -> int:
        """Points whose features are not computed yet."""
        return int(np.count_nonzero(self._pending)) if self.keep_features else 0

    def features(self) -> Any:
        """
        Return the per-point features as a core ``LocalFeatures`` viewing the map's arrays.

        Rows of points that entered since the last :meth:`compute_pending_features` are
        zero until that call fills them in place.
        """
        from .geometry import LocalFeatures
        if not self.keep_features:
            raise RuntimeError('this VoxelMap keeps no features (keep_features=False)')
        f = self._feat
        return LocalFeatures(f[:, _F_NORMAL], f[:, _F_CURV], f[:, _F_COV].reshape(-1, 3, 3),
                             f[:, _F_EVALS])

    def compute_pending_features(self, tree: Any, k: int, viewpoint: np.ndarray,
                                 workers: int = 1) -> int:
        """
        PCA features of the pending points from their ``k`` nearest map points.

        ``tree`` is a k-d tree over exactly :attr:`points` (e.g. the one the registration
        target built); normals are oriented towards ``viewpoint`` (the sensor position);
        curvature is the surface variation of Pauly, Gross and Kobbelt 2002. Returns the
        number of points featured.
        """
        from .geometry import symmetric_eig3
        rows = np.flatnonzero(self._pending)
        if rows.shape[0] == 0:
            return 0
        k = int(min(k, self.points.shape[0]))
        q = self.points[rows]
        f = self._feat
        if k < 3:
            f[rows] = 0.0
            f[rows, 2] = 1.0
            f[rows, 7::4] = 1e-6
        else:
            _, idx = tree.query(q, k=k, workers=workers)
            nb = self.points[idx.reshape(rows.shape[0], k)]
            d = nb - nb.mean(axis=1, keepdims=True)
            cov = np.matmul(d.transpose(0, 2, 1), d) / k
            evals, normals = symmetric_eig3(cov)
            evals = np.clip(evals, 0.0, None)
            flip = np.einsum('ij,ij->i', normals, np.asarray(viewpoint, dtype=float) - q) < 0
            normals[flip] *= -1
            total = evals.sum(axis=1)
            f[rows, _F_NORMAL] = normals
            f[rows, _F_CURV] = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 0.0)
            f[rows, _F_EVALS] = evals
            f[rows, _F_COV] = cov.reshape(-1, 9)
        self._pending[rows] = False
        return int(rows.shape[0])


# --------------------------------------------------------------------------- the pipeline
@dataclass
class ScanResult:
    """What one processed scan produced."""

    stamp_s: float
    T_odom_sensor: Transform
    registration: Any                  # core RegistrationResult, None for the first scan
    points: np.ndarray                 # (N, 3) filtered (and deskewed) scan, sensor frame
    num_input: int                     # points given to process()
    num_valid: int                     # after the finite and range filters
    initial_guess: Transform           # T_odom_sensor the ICP started from
    timing: Dict[str, float]           # seconds: preprocess, register, map, total
    first: bool = False
    index: int = 0
    source_rows: Optional[np.ndarray] = None   # rows of ``points`` registered (None: all)

    @property
    def rmse(self) -> float:
        return float(self.registration.rmse) if self.registration is not None else 0.0

    def residual_cloud(self) -> np.ndarray:
        """(K, 5) ``x, y, z`` (odom frame), residual [m], weight of the matched points."""
        reg = self.registration
        if reg is None or reg.correspondences is None or len(reg.correspondences) == 0:
            return np.zeros((0, 5))
        rows = np.asarray(reg.correspondences)[:, 0].astype(np.intp)
        if self.source_rows is not None:
            rows = self.source_rows[rows]
        xyz = transform_points(self.T_odom_sensor, self.points[rows])
        return np.column_stack([xyz, np.asarray(reg.residuals, dtype=float),
                                np.asarray(reg.weights, dtype=float)])


class ScanPipeline:
    """
    Track a range sensor's pose scan by scan (the ``scan_aligner`` node's logic).

    Parameters
    ----------
    registration : RegistrationConfig
        The core ICP configuration (``dof: planar`` makes the pipeline planar: poses are
        kept to x, y, yaw).
    config : PipelineConfig
        Reference, filters, motion prior, deskew, local map bounds.
    model : optional
        A preloaded model for ``reference: model`` (otherwise ``config.model_path`` is read
        with :func:`rangereg_ros.core.io.read_model`).

    """

    def __init__(self, registration: Optional[RegistrationConfig] = None,
                 config: Optional[PipelineConfig] = None, model: Any = None) -> None:
        from .config import default_config
        self.registration_config = registration if registration is not None \
            else default_config()
        self.config = config if config is not None else PipelineConfig()
        self._model = model
        self._build()
        self.reset()

    # ------------------------------------------------------------------ set-up
    def _build(self) -> None:
        from .icp import Registration
        self._reg = Registration(self.registration_config)
        self.planar = self.registration_config.dof == 'planar'
        self._model_target = None
        if self.config.reference == 'model':
            if self._model is None:
                self._model = load_model(self.config.model_path)
            self._model_target = self._reg.prepare_target(self._model)
        # Incremental local map: the target is the map as it is (sampling.apply_to: source),
        # so its features are kept per point by the map instead of recomputed every scan.
        self.incremental = (self.config.reference == 'local_map' and not self.planar
                            and self.registration_config.sampling_apply_to == 'source')
        m = self._reg.metric
        needs = bool(m.needs_target_normals or m.needs_covariances
                     or self._reg._needs_source_features())
        self.map = VoxelMap(self.config.local_map, keep_features=self.incremental and needs)

    def reconfigure(self, registration: RegistrationConfig, config: PipelineConfig) -> bool:
        """Swap configurations; keeps tracking unless the reference changed. True if reset."""
        old = self.config
        must_reset = (config.reference != old.reference or config.model_path != old.model_path
                      or config.local_map != old.local_map
                      or registration.dof != self.registration_config.dof)
        if config.model_path != old.model_path:
            self._model = None
        map_points = self.map.points
        self.registration_config, self.config = registration, config
        self._build()
        if must_reset:
            self.reset()
        else:
            self.map.set_points(map_points)
            if self._last_points is not None and self.config.reference == 'previous':
                self._target = self._reg.prepare_target(self._last_points)
            elif self.config.reference == 'local_map' and len(self.map):
                self._target = self._prepare_map_target(self.pose[:3, 3])
        return must_reset

    def _prepare_map_target(self, origin: np.ndarray) -> Any:
        self._map_changes, self._target_size = 0, len(self.map)
        return self._prepare_map_target_now(origin)

    def _prepare_map_target_now(self, origin: np.ndarray) -> Any:
        """
        Build the registration target for the local map.

        Incremental mode hands the map's kept features and its voxel edge to the core
        (which uses them as given: the target is not sampled) and features only the points
        that entered since the last scan, with the k-d tree the target built anyway.
        """
        if not self.incremental:
            return self._reg.prepare_target(self.map.points)
        edge = self.config.local_map.voxel_size
        if not self.map.keep_features:
            return self._reg.prepare_target(self.map.points, resolution=edge)
        feats = self.map.features()
        target = self._reg.prepare_target(self.map.points, features=feats, resolution=edge)
        level = target.levels[0]
        if self.map.num_pending:
            if level.features is not feats or len(level) != len(self.map):
                # the core did not keep the given arrays: feature the map, then prepare again
                from scipy.spatial import cKDTree
                self.map.compute_pending_features(cKDTree(self.map.points),
                                                  self.registration_config.features.k_neighbors,
                                                  origin)
                return self._reg.prepare_target(self.map.points, features=self.map.features(),
                                                resolution=edge)
            self.map.compute_pending_features(
                level.tree, self.registration_config.features.k_neighbors, origin)
        return target

    def reset(self) -> None:
        """Forget the trajectory and the map; the next scan starts at ``initial_pose``."""
        self.T_initial = pose_from_xyzrpy(self.config.initial_pose)
        if self.planar:
            self.T_initial = project_planar(self.T_initial)
        self.pose: Optional[Transform] = None
        self.delta = np.eye(4)          # T_last_current of the last motion
        self.delta_dt = 0.0             # seconds the last motion took
        self.last_stamp: Optional[float] = None
        self.count = 0
        self._last_points: Optional[np.ndarray] = None
        self._target = None
        self._map_changes, self._target_size = 0, 0
        self.map.clear()

    @property
    def initialized(self) -> bool:
        return self.pose is not None

    # ------------------------------------------------------------------ per scan
    def preprocess(self, points: np.ndarray, times: Optional[np.ndarray] = None
                   ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """
        Finite and range filter, degeneracy check; (points (N, 3), times or None).

        Raises ValueError naming the problem when the scan is unusable.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ValueError(f'Expected `points` to have shape (N, 3) or (N, 2), got '
                             f'{pts.shape}')
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(pts.shape[0])])
        t = None
        if times is not None:
            t = np.asarray(times, dtype=np.float64).reshape(-1)
            if t.shape[0] != pts.shape[0]:
                raise ValueError(f'times has {t.shape[0]} entries for {pts.shape[0]} points')
        n_in = pts.shape[0]
        if n_in == 0:
            raise ValueError('empty scan (0 points)')
        finite = np.isfinite(pts).all(axis=1)
        if t is not None:
            finite &= np.isfinite(t)
        with np.errstate(invalid='ignore', over='ignore'):
            r2 = np.einsum('ij,ij->i', pts, pts)
        cfg = self.config
        keep = finite & (r2 >= cfg.min_range ** 2) & (r2 <= cfg.max_range ** 2)
        n = int(keep.sum())
        if n < cfg.min_points:
            raise ValueError(
                f'scan has {n} valid points of {n_in} (need {cfg.min_points}; '
                f'{n_in - int(finite.sum())} non-finite, range filter '
                f'[{cfg.min_range}, {cfg.max_range}] m)')
        if not keep.all():
            pts = pts[keep]
            t = t[keep] if t is not None else None
        # principal spreads: collinear or identical points cannot be registered
        sub = pts[:: max(1, n // 5000)]
        ev = np.linalg.eigvalsh(np.cov(sub.T))
        spread = float(np.sqrt(max(ev[1], 0.0)))
        if spread < cfg.min_spread:
            kind = 'identical' if np.sqrt(max(ev[2], 0.0)) < cfg.min_spread else 'collinear'
            raise ValueError(f'scan points are {kind} (second principal spread {spread:.3g} m '
                             f'< min_spread {cfg.min_spread} m)')
        return pts, t

    def predict(self, stamp_s: float) -> Transform:
        """Predict the pose of a scan at ``stamp_s`` from the motion prior."""
        if self.pose is None:
            return self.T_initial.copy()
        if self.config.motion_prior == 'none' or self.delta_dt <= 0.0:
            return self.pose.copy()
        s = (stamp_s - self.last_stamp) / self.delta_dt
        s = float(np.clip(s, 0.0, 10.0))
        return self.pose @ scale_motion(self.delta, s)

    def process(self, points: np.ndarray, stamp_s: float, times: Optional[np.ndarray] = None,
                guess_T_odom_sensor: Optional[Transform] = None) -> ScanResult:
        """
        Align one scan and update the state; the state is untouched when this raises.

        Parameters
        ----------
        points : (N, 3) or (N, 2) array
            The scan in the sensor frame [m]; non-finite rows are dropped.
        stamp_s : float
            Scan time [s]; must increase from scan to scan.
        times : (N,) array, optional
            Per-point times in seconds relative to ``stamp_s`` (for ``deskew``).
        guess_T_odom_sensor : (4, 4), optional
            External initial guess replacing the motion prior.

        Raises
        ------
        ValueError
            Unusable scan (empty, too few valid points, degenerate, stamp not increasing).
        RegistrationError
            The core could not align the scan.

        """
        t0 = time.perf_counter()
        stamp_s = float(stamp_s)
        if not np.isfinite(stamp_s):
            raise ValueError(f'scan stamp is not finite ({stamp_s})')
        if self.last_stamp is not None and stamp_s <= self.last_stamp:
            raise ValueError(f'scan stamp {stamp_s:.6f} s does not advance past the last '
                             f'scan at {self.last_stamp:.6f} s (by '
                             f'{stamp_s - self.last_stamp:.6f} s)')
        if guess_T_odom_sensor is not None:
            guess_T_odom_sensor = np.asarray(guess_T_odom_sensor, dtype=np.float64)
            if guess_T_odom_sensor.shape != (4, 4) or not np.isfinite(guess_T_odom_sensor).all():
                raise ValueError('guess_T_odom_sensor must be a finite 4x4 matrix')
        pts, t = self.preprocess(points, times)
        dt = stamp_s - self.last_stamp if self.last_stamp is not None else 0.0
        if self.config.deskew and t is not None and self.delta_dt > 0.0:
            pts = deskew_points(pts, t, self.delta, self.delta_dt)
        guess = guess_T_odom_sensor if guess_T_odom_sensor is not None \
            else self.predict(stamp_s)
        if self.planar:
            guess = project_planar(guess)
        source, source_rows = pts, None
        if self.incremental:
            # one point per map insertion cell: registered, and inserted into the map
            lm = self.config.local_map
            source_rows = first_per_voxel(pts, lm.insert_fraction * lm.voxel_size)
            source = pts[source_rows]
        t1 = time.perf_counter()
        result = None
        pose = guess
        if self.config.reference == 'model':
            result = self._reg.register(pts, self._model_target, init_T_target_source=guess)
            pose = result.T_target_source
        elif self.pose is not None:
            if self.config.reference == 'previous':
                init = invert(self.pose) @ guess
                result = self._reg.register(pts, self._target, init_T_target_source=init)
                pose = self.pose @ result.T_target_source
            else:
                result = self._reg.register(source, self._target, init_T_target_source=guess)
                pose = result.T_target_source
        if self.planar:
            pose = project_planar(pose)
        if not np.isfinite(pose).all():
            raise RegistrationError('registration produced a non-finite pose')
        t2 = time.perf_counter()
        # commit: nothing above changed the state
        first = self.pose is None
        if not first:
            self.delta = invert(self.pose) @ pose
            self.delta_dt = dt
        self.pose = pose
        self.last_stamp = stamp_s
        if self.config.reference == 'previous':
            self._last_points = pts
            self._target = self._reg.prepare_target(pts)
        elif self.config.reference == 'local_map':
            added, removed = self.map.update(transform_points(pose, source), pose[:3, 3],
                                             thinned=source_rows is not None)
            self._map_changes += added + removed
            if self._target is None or self._map_changes > \
                    self.config.local_map.rebuild_fraction * self._target_size:
                self._target = self._prepare_map_target(pose[:3, 3])
        t3 = time.perf_counter()
        self.count += 1
        return ScanResult(
            stamp_s=stamp_s, T_odom_sensor=pose.copy(), registration=result, points=pts,
            num_input=int(np.asarray(points).shape[0]), num_valid=int(pts.shape[0]),
            initial_guess=guess, first=first, index=self.count - 1, source_rows=source_rows,
            timing={'preprocess': t1 - t0, 'register': t2 - t1, 'map': t3 - t2,
                    'total': t3 - t0})

    def map_points(self) -> np.ndarray:
        """Return the current reference as (M, 3) points in the odom (or model) frame."""
        if self.config.reference == 'local_map':
            return self.map.points.copy()
        if self.config.reference == 'previous':
            if self._last_points is None:
                return np.zeros((0, 3))
            return transform_points(self.pose, self._last_points)
        return model_points(self._model)

    def save_map(self, path: str) -> int:
        """Write :meth:`map_points` as a binary little-endian PLY; returns the point count."""
        pts = self.map_points()
        if pts.shape[0] == 0:
            raise ValueError('the map is empty: no scan has been aligned yet')
        write_ply_points(path, pts)
        return int(pts.shape[0])


# --------------------------------------------------------------------------- models, files
def load_model(path: str) -> Any:
    """Read a model file with the core reader; clear errors for a missing or bad path."""
    from pathlib import Path
    if not path:
        raise ConfigError('reference is model but model_path is empty')
    p = Path(path).expanduser()
    if not p.is_file():
        raise ConfigError(f'model_path {path!r} does not exist or is not a file')
    from .io import read_model
    return read_model(str(p))


def model_points(model: Any) -> np.ndarray:
    """Vertices or points of a model (ndarray, or an object with ``points``/``vertices``)."""
    if model is None:
        return np.zeros((0, 3))
    if isinstance(model, np.ndarray):
        return np.asarray(model, dtype=float)
    for name in ('points', 'vertices'):
        if hasattr(model, name):
            return np.asarray(getattr(model, name), dtype=float)
    raise TypeError(f'cannot take points from a {type(model).__name__}')


def write_ply_points(path: str, points: np.ndarray) -> None:
    """Minimal binary PLY writer (float32 x, y, z)."""
    pts = np.ascontiguousarray(points, dtype='<f4')
    header = ('ply\nformat binary_little_endian 1.0\ncomment rangereg_ros local map\n'
              f'element vertex {pts.shape[0]}\nproperty float x\nproperty float y\n'
              'property float z\nend_header\n')
    with open(path, 'wb') as fh:
        fh.write(header.encode('ascii'))
        fh.write(pts.tobytes())


# --------------------------------------------------------------------------- cross-check
class KissIcpCrosscheck:
    """
    kiss-icp (Vizzo et al. 2023) run on the same scans, expressed in our odom frame.

    kiss-icp is an optional dependency (a peer, imported here only). Its poses start at the
    identity at its first scan; they are mapped into our odom frame with our first pose.
    """

    def __init__(self, max_range: float = 100.0, min_range: float = 0.0,
                 voxel_size: Optional[float] = None, deskew: bool = False) -> None:
        try:
            from kiss_icp.config import load_config as kiss_load_config
            from kiss_icp.kiss_icp import KissICP
        except ImportError as err:
            raise ConfigError(f'crosscheck needs the kiss-icp package ({err})') from None
        cfg = kiss_load_config(None)
        cfg.data.max_range = float(max_range)
        cfg.data.min_range = float(min_range)
        cfg.data.deskew = bool(deskew)
        # kiss-icp's own default: voxel = max_range / 100 (its config otherwise keeps 1 m)
        cfg.mapping.voxel_size = float(voxel_size) if voxel_size else float(max_range) / 100.0
        self._factory = lambda: KissICP(cfg)
        self.reset()

    def reset(self) -> None:
        self._odom = self._factory()
        self._T_odom_kiss0: Optional[Transform] = None

    def update(self, points: np.ndarray, T_odom_sensor: Transform,
               times: Optional[np.ndarray] = None) -> Tuple[Transform, float, float]:
        """Register one scan; (kiss pose in our odom frame, deviation [m], [rad])."""
        from .geometry import transform_error
        pts = np.ascontiguousarray(points, dtype=np.float64)
        stamps = np.ascontiguousarray(times, dtype=np.float64) if times is not None \
            else np.array([])
        self._odom.register_frame(pts, stamps)
        if self._T_odom_kiss0 is None:
            self._T_odom_kiss0 = np.asarray(T_odom_sensor, dtype=float).copy()
        T = self._T_odom_kiss0 @ np.asarray(self._odom.last_pose, dtype=float)
        dt, dr = transform_error(T, T_odom_sensor)
        return T, dt, dr
