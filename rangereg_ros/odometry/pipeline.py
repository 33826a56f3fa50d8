"""
The per-scan odometry pipeline shared by the ``scan_aligner`` node and ``rangereg odometry``.

One :class:`ScanPipeline` holds everything the node does with a scan, so that the offline tool
runs the same code path with the same parameters:

1. range filter (``min_range``/``max_range``) and removal of non-finite points;
2. rejection of degenerate scans (too few points, collinear or identical points) before any
   state is touched, so a bad scan leaves the pipeline exactly as it was;
3. deskewing with per-point times under a constant-velocity model (``deskew``; any driver's
   time convention, :func:`rangereg_ros.messages.decode_times`);
4. prediction of the pose: constant-velocity motion prior (KISS-ICP, Vizzo et al., RA-L 2023,
   Sec. III-A), or an external guess (e.g. wheel odometry increments);
5. ICP with the core :class:`~rangereg_ros.core.icp.Registration` against the reference:
   the previous scan, a bounded local voxel map of recent aligned scans (KISS-ICP Sec. III-C),
   or a fixed model read from a file; along translation directions the scan hardly
   constrains (a corridor, a tunnel) the pose keeps the prediction (``degeneracy.threshold``,
   :meth:`ScanPipeline._prior_where_degenerate`);
6. map update.

The instant of a pose: ``ScanResult.T_odom_sensor`` is the sensor's pose at
``ScanResult.stamp_s``, and ``ScanResult.points`` are in the sensor frame at that instant. For
a scan whose per-point times are used (``deskew``) that instant is the middle of its sweep,
``header stamp + (first + last point time) / 2`` (``sweep_offset_s`` after the stamp);
without times it is the header stamp, the only instant known. ``rangereg odometry`` writes
its trajectory with ``stamp_s``, and published poses should carry it. Not kiss-icp's last
point, nor the header stamp: the scan is deskewed to and registered at the sweep's middle,
where an error of the velocity estimate bends it both ways and shifts it not at all, whereas
at an end of the sweep (the header stamp, for most drivers, was the reference before) it
shifts the whole scan, and so the pose, which feeds the next velocity estimate: with the stamp
at the start that loop only just converges, and deskewing made drift worse. Carrying the
pose from the middle to an end with the estimated velocity would add that error again (by
half a sweep's worth, measured 2x the ATE for end-stamped clouds); at the middle the published
pose is the registered one, it is the same instant whatever the driver's convention and
header stamp (the same points give the same trajectory), it is where the rigid fit of a scan
that is not deskewed lies, and the first pose (``initial_pose``) is exact. The first two
scans, aligned before any motion is known, are deskewed and re-mapped once the second gives it.

No ROS imports here: numpy, scipy, the core and the time-field decoder only.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import time
from typing import Any, Deque, Dict, Optional, Tuple
import warnings

import numpy as np

from rangereg_ros.core.config import default_config, RegistrationConfig
from rangereg_ros.core.correlative import correlative_match, LikelihoodGrid, pose2d
from rangereg_ros.core.geometry import (invert, make_transform, orthonormalize,
                                        range_filter,
                                        pose_from_xyzrpy, project_planar, se3_exp, se3_log,
                                        skew, transform_points)
from rangereg_ros.core.icp import Registration
from rangereg_ros.core.io import load_model, model_points, write_ply
from rangereg_ros.core.types import RegistrationError, Transform
from rangereg_ros.core.voxel import first_per_voxel
from rangereg_ros.core.voxel_hash import GridView
from rangereg_ros.messages import decode_times

from .config import PipelineConfig
from .local_map import VoxelMap
from .motion import deskew_points, scale_motion

#: a held degenerate direction stays held while the scan's weak direction is within 30 degrees
_HOLD_COS = float(np.cos(np.radians(30.0)))


@dataclass
class ScanResult:
    """What one processed scan produced."""

    stamp_s: float                     # the pose's instant: header stamp + sweep_offset_s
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
    deskewed: bool = False             # the points were deskewed with per-point times
    sweep_offset_s: float = 0.0        # stamp_s minus the header stamp (the sweep's middle)
    # translation directions the scan hardly constrained (x, y, z unit vector in the sensor
    # frame, the share of the motion along it taken from the prediction; degeneracy.*), and
    # the best / worst translation information ratio (0: not analysed)
    degenerate_directions: Tuple[Tuple[float, float, float, float], ...] = ()
    degeneracy_ratio: float = 0.0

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
                 config: Optional[PipelineConfig] = None, model: Any = None,
                 defer_map_update: bool = False) -> None:
        self.registration_config = registration if registration is not None \
            else default_config()
        self.config = config if config is not None else PipelineConfig()
        self._model = model
        # the local map takes a scan at the next process() or flush_map() instead of before
        # process() returns: the node publishes the pose first (results are the same)
        self.defer_map_update = bool(defer_map_update)
        self._pending_map: Optional[Tuple[np.ndarray, np.ndarray, bool, bool]] = None
        self._warned: set = set()
        self._build()
        self.reset()

    # ------------------------------------------------------------------ set-up
    def _build(self) -> None:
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
                     or self._reg.needs_source_features)
        self.map = VoxelMap(self.config.local_map, keep_features=self.incremental and needs,
                            feature_k=self.registration_config.features.k_neighbors)

    def reconfigure(self, registration: RegistrationConfig, config: PipelineConfig) -> bool:
        """Swap configurations; keeps tracking unless the reference changed. True if reset."""
        old = self.config
        must_reset = (config.reference != old.reference or config.model_path != old.model_path
                      or config.local_map != old.local_map
                      or registration.dof != self.registration_config.dof)
        if config.model_path != old.model_path:
            self._model = None
        self.flush_map()
        map_points = self.map.points
        self.registration_config, self.config = registration, config
        self._build()
        if must_reset:
            self.reset()
        else:
            self.map.set_points(map_points, None if self.pose is None else self.pose[:3, 3])
            if self._last_points is not None and self.config.reference == 'previous':
                self._target = self._reg.prepare_target(self._last_points)
            elif self.config.reference == 'local_map' and len(self.map):
                self._renew_target()
                self._target = self._prepare_map_target()
        return must_reset

    def _prepare_map_target(self) -> Any:
        """
        Build the registration target for the local map and restart the change count.

        Incremental mode hands the map's kept features, its voxel edge and its voxel hash
        grid (the nearest-neighbour index, showing the points up to the last renewal) to the
        core, which uses them as given: the target is not sampled and no k-d tree is built,
        so this is cheap enough for every scan.
        """
        if not self.incremental:
            return self._reg.prepare_target(self.map.points)
        feats = self.map.features() if self.map.keep_features else None
        lazy = self.map.ensure_features if feats is not None and \
            self.config.local_map.lazy_features else None
        return self._reg.prepare_target(self.map.points, features=feats,
                                        resolution=self.config.local_map.voxel_size,
                                        index=GridView(self.map.grid, self._target_birth),
                                        ensure_features=lazy)

    def _add_to_map(self, points_odom: np.ndarray, origin: np.ndarray, thinned: bool,
                    constrained: bool = True) -> None:
        """
        Put a registered scan into the local map, and renew the target when due.

        A rebuilt target (a sampled one, the planar pipeline's) is rebuilt once the points
        added and removed since its last build exceed ``rebuild_fraction`` of it. The
        incremental map is searched in place and its target renewed after every scan whose
        registration constrained every direction; a scan that took part of its pose from the
        motion prior (a degenerate direction, :meth:`_prior_where_degenerate`) is kept out
        of the target (:class:`~rangereg_ros.core.voxel_hash.GridView` hides later
        insertions) until ``rebuild_fraction`` of the map has changed, so that a trajectory
        through a tunnel does not follow its own newest, prior-made poses (measured on
        test_degeneracy's tunnel: with every scan searched at once the floor height wandered
        1.3 cm in 24 scans, against 4 mm).
        """
        added, removed = self.map.update(points_odom, origin, thinned=thinned)
        self._map_changes += added + removed
        renew = self._target is None or self._map_changes > \
            self.config.local_map.rebuild_fraction * self._target_size
        if renew or (self.incremental and constrained):
            self._renew_target()
        if renew or self.incremental:
            self._target = self._prepare_map_target()

    def _renew_target(self) -> None:
        """Let the target show the whole map as it is now; restart the change count."""
        self._map_changes, self._target_size = 0, len(self.map)
        self._target_birth = self.map.grid.inserts - 1

    def reset(self) -> None:
        """Forget the trajectory and the map; the next scan starts at ``initial_pose``."""
        self.T_initial = pose_from_xyzrpy(self.config.initial_pose)
        if self.planar:
            self.T_initial = project_planar(self.T_initial)
        self.pose: Optional[Transform] = None
        self.delta = np.eye(4)          # T_last_current of the last motion
        self.delta_dt = 0.0             # seconds the last motion took
        # of the last 50 stamp intervals, which differed from the one before by > 2.5x
        self._dt_jumps: Deque[bool] = deque(maxlen=50)
        self._prior_dt = 0.0            # seconds the motion prior bridges (see _windows)
        # unit directions (odom frame) of the weak directions that took the whole motion from
        # the prior at the last scan (the hysteresis of _prior_where_degenerate)
        self._degenerate_latched = np.zeros((0, 3))
        self.last_stamp: Optional[float] = None
        self.count = 0
        self._last_points: Optional[np.ndarray] = None
        self._target = None
        self._map_changes, self._target_size = 0, 0
        self._target_birth = -1         # the map's insertions the target shows (_add_to_map)
        self._first_sweep: Optional[Tuple[np.ndarray, ...]] = None   # see _deskew_first_two
        self._recent_rmse: deque = deque(maxlen=20)
        self.retries = 0                # scans registered a second time (motion_prior_retry)
        self._pending_map = None
        self.map.clear()

    def reseed(self, T_ref_sensor: Transform) -> None:
        """
        Continue tracking from the pose ``T_ref_sensor`` (e.g. a localiser's ``/initialpose``).

        With ``reference: model`` the next scan is registered starting from this pose, the
        motion prior restarting at rest; with another reference the map and the trajectory
        are dropped as by :meth:`reset` and the next scan starts a new one at this pose.
        Raises ValueError (state unchanged) unless ``T_ref_sensor`` is a finite 4x4.
        """
        T = np.asarray(T_ref_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError('reseed needs a finite 4x4 pose')
        if self.planar:
            T = project_planar(T)
        if self.config.reference != 'model':
            self.reset()
        self.T_initial = T.copy()
        if self.pose is not None:
            self.pose = T.copy()
        self.delta, self.delta_dt = np.eye(4), 0.0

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
        pts = np.asarray(points)
        if pts.dtype not in (np.float32, np.float64) or not pts.flags.c_contiguous:
            pts = np.ascontiguousarray(pts, dtype=np.float64)      # float32 stays float32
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
        cfg = self.config
        pts, t, nonfinite = range_filter(pts, t, cfg.min_range, cfg.max_range)
        n = pts.shape[0]
        if n < cfg.min_points:
            raise ValueError(
                f'scan has {n} valid points of {n_in} (need {cfg.min_points}; '
                f'{nonfinite} non-finite, range filter '
                f'[{cfg.min_range}, {cfg.max_range}] m)')
        # principal spreads: collinear or identical points cannot be registered (from about
        # 1,000 points: 0.03 ms, 0.12 from 5,000)
        sub = pts[:: max(1, n // 1000)]
        ev = np.linalg.eigvalsh(np.cov(sub.T))
        spread = float(np.sqrt(max(ev[1], 0.0)))
        if spread < cfg.min_spread:
            kind = 'identical' if np.sqrt(max(ev[2], 0.0)) < cfg.min_spread else 'collinear'
            raise ValueError(f'scan points are {kind} (second principal spread {spread:.3g} m '
                             f'< min_spread {cfg.min_spread} m)')
        return pts, t

    @property
    def stamps_jitter(self) -> bool:
        """Whether the recent stamp intervals jump (``motion_prior: auto`` then ignores them)."""
        return sum(self._dt_jumps) >= 2

    def predict(self, stamp_s: float) -> Transform:
        """Predict the pose of a scan at ``stamp_s`` from the motion prior."""
        if self.pose is None:
            return self.T_initial.copy()
        if self.config.motion_prior == 'none' or self.delta_dt <= 0.0:
            return self.pose.copy()
        if self.config.motion_prior == 'constant_increment' or (
                self.config.motion_prior == 'auto' and self.stamps_jitter):
            return self.pose @ self.delta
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
            The scan's header stamp [s]; must increase from scan to scan. The result's
            ``stamp_s`` is the pose's instant (the sweep's middle when times are used).
        times : (N,) array, optional
            Per-point times (for ``deskew``): seconds after ``stamp_s``, as the decoders give
            them, or any convention :func:`~rangereg_ros.messages.decode_times` reads.
            Unusable times (all equal, no convention, a span longer than the scan period)
            leave the scan undeskewed, with one warning per kind of problem.
        guess_T_odom_sensor : (4, 4), optional
            External initial guess replacing the motion prior.

        Raises
        ------
        ValueError
            Unusable scan (empty, too few valid points, degenerate, stamp not increasing).
        RegistrationError
            The core could not align the scan.

        """
        self.flush_map()                  # the last scan's, if deferred (defer_map_update)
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
        pts, t = self.preprocess(points, self._sweep_times(points, times, stamp_s))
        dt = stamp_s - self.last_stamp if self.last_stamp is not None else 0.0
        # deskewed to, registered at and stamped with the sweep's middle (module docstring);
        # the state (pose, motion) is at the middles, the stamps are the headers'
        sweep_offset = 0.5 * (float(t.min()) + float(t.max())) if t is not None else 0.0
        deskewed = t is not None and self.delta_dt > 0.0
        if deskewed:
            pts = deskew_points(pts, t - sweep_offset, self.delta, self.delta_dt)
        guess = guess_T_odom_sensor if guess_T_odom_sensor is not None \
            else self.predict(stamp_s)
        # the correlative windows grow with the time the motion prior bridges
        self._prior_dt = dt if guess_T_odom_sensor is None else 0.0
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
        if self.config.reference == 'model' or self.pose is not None:
            result, pose = self._align_checked(pts, source, guess)
        pose, weak, weak_ratio, latched = self._prior_where_degenerate(guess, result, pose,
                                                                       source)
        if self.planar:
            pose = project_planar(pose)
        if not np.isfinite(pose).all():
            raise RegistrationError('registration produced a non-finite pose')
        t2 = time.perf_counter()
        # commit: nothing above changed the state
        first = self.pose is None
        if t is not None and not deskewed and not first and self._first_sweep is not None:
            pts, source = self._deskew_first_two(pts, t - sweep_offset, source_rows, pose, dt)
            deskewed = True
        elif first and t is not None and self.config.reference != 'model':
            self._first_sweep = (pts, t - sweep_offset, source_rows)
        else:
            self._first_sweep = None
        if not first:
            self.delta = self._prior_motion_where_partial(invert(self.pose) @ pose, guess,
                                                          weak)
            if self.delta_dt > 0.0 and dt > 0.0:
                r = dt / self.delta_dt
                self._dt_jumps.append(not 0.4 <= r <= 2.5)
            self.delta_dt = dt
        self.pose = pose
        self.last_stamp = stamp_s
        self._degenerate_latched = latched
        if self.config.reference == 'previous':
            self._last_points = pts
            self._target = self._reg.prepare_target(pts)
        elif self.config.reference == 'local_map':
            self._pending_map = (transform_points(pose, source), pose[:3, 3],
                                 source_rows is not None, not weak)
            if not self.defer_map_update:
                self.flush_map()
        t3 = time.perf_counter()
        if result is not None:
            self._recent_rmse.append(float(result.rmse))
        self.count += 1
        return ScanResult(
            stamp_s=stamp_s + sweep_offset, T_odom_sensor=pose.copy(), registration=result,
            points=pts,
            num_input=int(np.asarray(points).shape[0]), num_valid=int(pts.shape[0]),
            initial_guess=guess, first=first, index=self.count - 1, source_rows=source_rows,
            deskewed=deskewed, sweep_offset_s=sweep_offset,
            degenerate_directions=weak, degeneracy_ratio=weak_ratio,
            timing={'preprocess': t1 - t0, 'register': t2 - t1, 'map': t3 - t2,
                    'total': t3 - t0})

    def _align(self, pts: np.ndarray, source: np.ndarray,
               guess: Transform) -> Tuple[Any, Transform]:
        """ICP of the scan against the reference from ``guess``; (result, T_odom_sensor)."""
        if self.config.reference == 'model':
            result = self._reg.register(pts, self._model_target, init_T_target_source=guess)
            return result, result.T_target_source
        if self.config.reference == 'previous':
            result = self._reg.register(pts, self._target,
                                        init_T_target_source=invert(self.pose) @ guess)
            return result, self.pose @ result.T_target_source
        result = self._reg.register(source, self._target, init_T_target_source=guess)
        return result, result.T_target_source

    def _align_checked(self, pts: np.ndarray, source: np.ndarray,
                       guess: Transform) -> Tuple[Any, Transform]:
        """
        Align from the prediction; when that fails or fits suspiciously badly, also from rest.

        A motion prior that has gone wrong (a jittery stamp scaling the last motion, a spin
        the previous scan got wrong) starts ICP in another basin, and a wrong pose then
        pollutes the map. With ``motion_prior_retry`` = k > 0, a result whose inlier RMSE
        exceeds k times the median of the recent scans', or a failed registration, is
        registered again from the last pose (no motion), and the lower-RMSE alignment is kept.
        With ``correlative.mode`` (planar only) such a scan (``suspect``; also one whose
        likelihood score is below ``correlative.min_score``), or every scan (``always``), is
        also searched exhaustively around the prediction (:meth:`_correlative_pose`) and
        registered from the best pose found; of all the alignments the one whose pose puts
        the scan's points where the map's likelihood, less a motion-prior penalty on its
        distance from the prediction or the last pose (``correlative.prior_weight``), is
        highest is kept, if it beats the prediction's by ``correlative.min_gain`` (in a
        corridor all poses along it score alike, and the prediction is the better guess).
        """
        k = self.config.motion_prior_retry
        mode = self.config.correlative.mode if self.planar else 'off'
        if not ((k > 0 or mode != 'off') and self.pose is not None):
            return self._align(pts, source, guess)
        try:
            result, pose = self._align(pts, source, guess)
        except RegistrationError:
            result, pose = None, None
        typical = float(np.median(self._recent_rmse)) if self._recent_rmse else np.inf
        suspect = result is None or (k > 0 and result.rmse > k * typical)
        grid = None
        if not suspect and mode == 'suspect' and self.config.correlative.min_score > 0:
            grid = self._likelihood_grid()
            suspect = grid is not None and \
                grid.score(pose, pts) < self.config.correlative.min_score
        if not suspect and mode != 'always':
            return result, pose
        tries = [(result, pose)] if result is not None else []
        error = None
        if suspect and k > 0:
            try:
                tries.append(self._align(pts, source, self.pose))
                self.retries += 1
            except RegistrationError as exc:
                error = exc
        if mode != 'off':
            grid = grid if grid is not None else self._likelihood_grid()
            if grid is not None:
                T_csm = self._correlative_pose(grid, pts, guess)
                # ICP from the search's pose unless an alignment already lies within two
                # lattice steps of it (the same basin: ICP would end where it did)
                cfg = self.config.correlative
                near = [np.hypot(*(T_csm[:2, 3] - p[:2, 3])) <= 2 * cfg.resolution
                        and abs(np.arctan2(p[1, 0] * T_csm[0, 0] - p[0, 0] * T_csm[1, 0],
                                           p[0, 0] * T_csm[0, 0] + p[1, 0] * T_csm[1, 0]))
                        <= np.radians(2 * cfg.angular_step_deg) for _, p in tries]
                if not any(near):
                    try:
                        tries.append(self._align(pts, source, T_csm))
                    except RegistrationError as exc:
                        error = exc
        if not tries:
            raise error if error is not None else RegistrationError(
                'registration failed from the prediction')
        if mode == 'off' or grid is None:
            return min(tries, key=lambda rp: rp[0].rmse)
        cfg = self.config.correlative
        refs = [guess, self.pose] if cfg.include_rest else [guess]
        scale = np.maximum(self._windows(), 1e-3)
        scores = [grid.score(p, pts) - cfg.prior_weight * min(
            np.sum((np.array([np.hypot(*(p[:2, 3] - r[:2, 3])),
                              np.arctan2(r[0, 0] * p[1, 0] - r[1, 0] * p[0, 0],
                                         r[0, 0] * p[0, 0] + r[1, 0] * p[1, 0])]) / scale) ** 2)
            for r in refs) for _, p in tries]
        best = int(np.argmax(scores))
        if result is not None and scores[best] < scores[0] + self.config.correlative.min_gain:
            return tries[0]                    # not clearly better than the prediction's
        return tries[best]

    def _likelihood_grid(self) -> Any:
        """Return the reference's likelihood table (rebuilt when the target is), or None."""
        cache = getattr(self, '_csm_cache', None)
        target = self._model_target if self.config.reference == 'model' else self._target
        if cache is not None and cache[0] is target:
            return cache[1]
        ref = self.map_points()
        cfg = self.config.correlative
        grid = LikelihoodGrid(ref, cfg.resolution, cfg.sigma,
                              margin=cfg.linear_window + cfg.coarse_factor * cfg.resolution) \
            if ref.shape[0] else None
        self._csm_cache = (target, grid)
        return grid

    def _windows(self) -> Tuple[float, float]:
        """
        Half-widths of the correlative search [m, rad] for the scan being registered.

        The configured windows, widened to ``window_speed`` and ``window_turn_rate_deg``
        times the time since the last scan (at most ``window_max`` and
        ``angular_window_max_deg``) when the prediction is the motion prior's: a
        constant-velocity prediction is off by the change of velocity times that time (a
        constant-increment one, by the change of motion since the last scan, which the
        speeds over that time bound as well), which a gap in the stream (dropped scans, a
        log of keyframes such as GMapping's corrected logs, one scan a metre or half a
        radian) makes larger than any fixed window.
        """
        cfg = self.config.correlative
        dt = self._prior_dt
        return (max(cfg.linear_window, min(cfg.window_speed * dt, cfg.window_max)),
                np.radians(max(cfg.angular_window_deg,
                               min(cfg.window_turn_rate_deg * dt, cfg.angular_window_max_deg))))

    def _correlative_pose(self, grid: Any, pts: np.ndarray, guess: Transform) -> Transform:
        """Search the table around ``guess`` (and the last pose); the best lattice pose."""
        cfg = self.config.correlative
        self.correlative_searches = getattr(self, 'correlative_searches', 0) + 1
        linear, angular = self._windows()
        match = correlative_match(
            grid, pts, guess, linear, angular,
            np.radians(cfg.angular_step_deg), cfg.coarse_factor, cfg.max_points,
            extra=pose2d(self.pose) if cfg.include_rest else None)
        return match.T

    def _prior_where_degenerate(self, prior: Transform, result: Any, pose: Transform,
                                source: np.ndarray
                                ) -> Tuple[Transform, Tuple, float, np.ndarray]:
        """
        Keep the prediction's translation along the directions the scan does not constrain.

        Degeneracy-aware ICP's solution remapping (Zhang, Kaess and Singh, ICRA 2016) on the
        converged result. The core's covariance ``sigma^2 H^-1`` is over twists (rx, ry, rz,
        tx, ty, tz), rotation first, of left increments in the registration target's frame
        (odom or the model; the previous scan's sensor frame for ``reference: previous``),
        rotating about that frame's origin. It is moved to the registered scan's centroid,
        where rotation and translation separate, and the rotation is marginalised (the Schur
        complement of the translation information). The increment from the prediction to the
        ICP pose, a twist at the centroid (``se3_log``), then loses the part ``share`` of its
        component along each weak eigen-direction: with ``rho`` = best / its information,
        ``share`` = 0 up to ``rho = threshold / 2``, 1/2 at ``threshold``, 1 from twice it
        (log-linear), and 1 while a direction that had it keeps ``rho >= hold x threshold``
        (hysteresis, :class:`~.config.DegeneracyConfig`). Share 1 is Zhang's projection onto
        the well-conditioned directions. Planar results stay planar (their covariance holds
        rz, tx, ty only, and the centroid is taken at z = 0). Not the core's ``Degeneracy``:
        its rotations about the target's origin, scaled by the scan's radius, flag roll and
        pitch in every simulated street scan (condition numbers 100-600, a corridor's too).

        Returns the pose, ``((x, y, z, share), ...)`` for the directions with a share (unit
        vectors in the sensor frame, largest component positive), the ratio of the best
        to the worst translation information (0 when not analysed), and the directions that
        took all of it (odom frame; the hysteresis state, committed by :meth:`process`).
        """
        threshold = self.config.degeneracy.threshold
        held = self._degenerate_latched
        if not threshold or result is None:
            return pose, (), 0.0, held
        cov = np.asarray(result.covariance, dtype=float)
        if cov.shape != (6, 6) or not np.isfinite(cov).all():
            return pose, (), 0.0, held
        T_odom_target = self.pose if self.config.reference == 'previous' else np.eye(4)
        T_ts = invert(T_odom_target) @ pose
        T_tp = invert(T_odom_target) @ prior
        c = transform_points(T_ts, source).mean(axis=0)
        if self.planar:
            c[2] = 0.0
        ad = np.eye(6)
        ad[3:, :3] = -skew(c)                     # the same twist at c: v_c = v - c x w
        cov_c = ad @ cov @ ad.T
        rot, trans = ((np.array([2]), np.array([3, 4])) if self.planar
                      else (np.arange(3), np.arange(3, 6)))
        n = len(rot)
        info = np.linalg.pinv(cov_c[np.ix_(np.r_[rot, trans], np.r_[rot, trans])])
        schur = info[n:, n:] - info[n:, :n] @ np.linalg.pinv(info[:n, :n]) @ info[:n, n:]
        lam, vec = np.linalg.eigh(0.5 * (schur + schur.T))
        lam = np.clip(lam, 0.0, None)
        if not lam[-1] > 0.0:
            return pose, (), 0.0, held
        with np.errstate(divide='ignore'):
            rho = lam[-1] / lam
        share = np.clip(0.5 + np.log(rho / threshold) / np.log(4.0), 0.0, 1.0)
        # Hysteresis: a direction that took the whole motion from the prior at the last scan
        # keeps doing so while its ratio stays at or above hold x threshold and it points
        # within 30 degrees of where it did. The ratio of one straight corridor or tunnel
        # varies 3x from scan to scan with the noise of a few normals (test_degeneracy:
        # 35-200, 40-150), and every partial share loses that part of the motion to ICP,
        # which sticks to the map there, and the constant-velocity prior then carries it on.
        R_odom_target = T_odom_target[:3, :3]
        dirs_odom = (R_odom_target[:, :len(trans)] @ vec).T if self.planar \
            else (R_odom_target @ vec).T
        if len(held):
            near = np.abs(dirs_odom @ held.T).max(axis=1) > _HOLD_COS
            share[near & (rho >= self.config.degeneracy.hold * threshold)] = 1.0
        latched = dirs_odom[share >= 1.0]
        weak = share > 0.0
        if not weak.any():
            return pose, (), float(rho[0]), latched
        M = np.zeros((6, int(weak.sum())))
        M[trans] = vec[:, weak]
        C = make_transform(np.eye(3), c)
        xi = se3_log(invert(C) @ T_ts @ invert(T_tp) @ C)
        xi = xi - M @ (share[weak] * (M.T @ xi))
        # re-orthonormalised as the core leaves its results: the prediction is carried on
        T_ts = orthonormalize(C @ se3_exp(xi) @ invert(C) @ T_tp)
        dirs = []
        for e, w in zip((T_ts[:3, :3].T @ M[3:]).T, share[weak]):
            e = e / np.linalg.norm(e)
            e = e if e[np.argmax(np.abs(e))] > 0 else -e
            dirs.append((float(e[0]), float(e[1]), float(e[2]), float(w)))
        return T_odom_target @ T_ts, tuple(dirs), float(rho[0]), latched

    def _prior_motion_where_partial(self, delta: Transform, guess: Transform,
                                    weak: Tuple) -> Transform:
        """
        Return the last motion ``delta`` with the prediction's translation where ICP had a part.

        Along a direction the scan constrained only in part (a share strictly between 0 and
        1, :meth:`_prior_where_degenerate`), the pose took that part of ICP's correction, but
        the motion that the constant-velocity prior carries on keeps the prediction's
        component (``guess``: the motion prior's or the external guess). A velocity from one
        poorly constrained pose difference is noisier than the pose (it is the difference of
        two), and a direction that then latches carries its error on every scan: in
        test_degeneracy's tunnel the robot at rest slid 5-10 mm along the tunnel on its
        second scan (degeneracy ratio 20-49 against a one-scan map, share below 1/2), and the
        latched prior kept that slide as a velocity. Over 32 nanometre draws of the tunnel
        (``bench/degeneracy_draws.py --draws 32``) 26 held within 0.2 m instead of 18, the
        median worst error 9.1 cm instead of 18.8. With no partial direction, ``delta`` as is.
        """
        part = [d[:3] for d in weak if 0.0 < d[3] < 1.0]
        if not part:
            return delta
        prior = invert(self.pose) @ guess
        out = delta.copy()
        for e in part:
            e = delta[:3, :3] @ np.asarray(e)           # the new sensor frame -> the last's
            out[:3, 3] -= e * float(e @ (delta[:3, 3] - prior[:3, 3]))
        return out

    # ------------------------------------------------------------------ deskew
    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(message + ' (warned once)', RuntimeWarning, stacklevel=3)

    def _deskew_first_two(self, pts: np.ndarray, t: np.ndarray, rows: Optional[np.ndarray],
                          pose: Transform, dt: float) -> Tuple[np.ndarray, np.ndarray]:
        """
        Deskew the first two scans once the second gives the first motion, and remap them.

        Neither could be deskewed before (no motion known), and they were aligned to each
        other as they were, equally bent; left so in the local map they would bend the
        following, deskewed scans' alignments for as long as they stay in it. Returns the
        second scan's deskewed points and its registered rows (``rows``).
        """
        pts0, t0, rows0 = self._first_sweep
        self._first_sweep = None
        delta = invert(self.pose) @ pose
        if self.config.reference == 'local_map':
            first = deskew_points(pts0, t0, delta, dt)
            self.map.clear()
            self.map.update(transform_points(self.pose, first if rows0 is None else first[rows0]),
                            self.pose[:3, 3], thinned=rows0 is not None)
            self._target = None
        pts = deskew_points(pts, t, delta, dt)
        return pts, (pts if rows is None else pts[rows])

    def _sweep_times(self, points: Any, times: Optional[np.ndarray], stamp_s: float
                     ) -> Optional[np.ndarray]:
        """Per-point seconds after the stamp to deskew with, or None (``deskew``, bad times)."""
        mode = self.config.deskew
        if times is None or not mode:
            if times is None and mode == 'true':
                self._warn_once('none', 'deskew is true but the scans carry no per-point '
                                'times; they are aligned without deskewing')
            return None
        t = np.asarray(times).reshape(-1)
        if t.shape[0] != np.shape(points)[0]:
            return times                       # preprocess() names the mismatch
        dec = decode_times(t, stamp_s, stamp=self.config.deskew_stamp)
        problem, kind = dec.problem, dec.kind
        period = self.delta_dt or (stamp_s - self.last_stamp if self.last_stamp else 0.0)
        if not problem and period > 0.0:
            # a sweep lasts about a scan period (less for a partial field of view)
            span = float(np.nanmax(dec.times) - np.nanmin(dec.times))
            if not 1e-3 * period <= span <= 1.5 * period + 1e-3:
                problem, kind = (f'they span {span:.3g} s but the scans come every '
                                 f'{period:.3g} s'), 'period'
        if problem:
            self._warn_once(kind, f'per-point times unusable: {problem}; such scans are '
                            'aligned without deskewing')
            return None
        return dec.times

    def flush_map(self) -> float:
        """
        Put the last registered scan into the local map if that was deferred; seconds taken.

        With ``defer_map_update`` :meth:`process` leaves the insertion (and the new points'
        features, the renewed target) to this call or to the next :meth:`process`, so that a
        caller can publish the pose first; the map, and every later result, are the same.
        """
        if self._pending_map is None:
            return 0.0
        t0 = time.perf_counter()
        points_odom, origin, thinned, constrained = self._pending_map
        self._pending_map = None
        self._add_to_map(points_odom, origin, thinned, constrained=constrained)
        return time.perf_counter() - t0

    def map_points(self) -> np.ndarray:
        """Return the current reference as (M, 3) points in the odom (or model) frame."""
        self.flush_map()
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
        write_ply(path, pts)
        return int(pts.shape[0])
