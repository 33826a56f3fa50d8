"""
The ``scan_aligner`` node: range scans in; base pose, TF, odometry and residuals out.

A thin rclpy layer over :class:`rangereg_ros.odometry.ScanPipeline` (the same code path
as ``rangereg odometry``). Interface (relative names, remappable):

- in: ``points`` (sensor_msgs/PointCloud2) or, with ``input: laser_scan``, ``scan``
  (sensor_msgs/LaserScan); sensor-data QoS (``qos.reliability: reliable`` for reliable);
  optional ``initial_guess.topic`` (nav_msgs/Odometry, e.g. wheel odometry);
  ``/tf_static`` (tf2_msgs/TFMessage: the sensor's mounting, ``base_frame -> scan frame``,
  chains composed); with ``reference: model`` also ``/initialpose``
  (geometry_msgs/PoseWithCovarianceStamped in ``map_frame``: re-seeds the pose);
- out: ``/tf`` (``odom -> base_frame``, and ``map -> odom`` with ``reference: model``;
  ``invert_tf`` publishes the inverses, ``publish_tf: false`` nothing), ``~/pose``
  (PoseStamped: the base in ``odom_frame``, in ``map_frame`` with ``reference: model``),
  ``~/odometry`` (Odometry: the base in ``odom_frame``, twist in the base frame, pose and
  twist covariance from the registration), ``~/path`` (Path, bounded, the ``~/pose`` poses),
  ``~/residual`` (Float64 inlier RMSE [m]), ``~/residuals`` (PointCloud2 x, y, z, residual,
  weight), ``~/local_map`` (PointCloud2, only while subscribed), ``~/map`` (PointCloud2, the
  prior map with ``reference: model``; reliable, transient-local), ``/diagnostics``; with
  ``crosscheck.kiss_icp`` also ``~/crosscheck/pose`` and ``~/crosscheck/deviation``; after
  ``~/analyze_motion`` ``~/motion_field`` and ``~/motion_markers``;
- services: ``~/reset``, ``~/save_map`` and ``~/analyze_motion``, all std_srvs/Trigger.

Frames: scans are registered in their own (sensor) frame; with ``X = T_base_sensor`` from
``/tf_static`` the base pose is ``X T_odom_sensor X^-1`` (see
:mod:`rangereg_ros.odometry.frames`). The first scan waits up to ``extrinsic.timeout`` for
``X``; then identity is used with one warning naming the frame pair.

Real time: the subscription callback only queues the message; one worker thread aligns the
queued scans in order. At most ``max_pending`` scans wait: when another arrives the oldest
waiting one is dropped and counted as skipped, so the node never falls more than
``max_pending`` scans behind. The default 2 absorbs one slow scan (at 10 Hz, one that takes
up to 200 ms) without losing a scan; 1 keeps only the newest (lowest latency).

For large clouds across processes, select the shipped Fast DDS profile: ``export
FASTRTPS_DEFAULT_PROFILES_FILE=<prefix>/share/rangereg_ros/config/fastdds_large_clouds.xml``.
"""

from __future__ import annotations

from collections import deque
import json
import os
import sys
import threading
import time
from typing import Any, Dict, List, Optional, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
import numpy as np
from rangereg_ros.core import kernels
from rangereg_ros.core.geometry import invert, pose_from_xyzrpy, transform_points
from rangereg_ros.core.io import load_model
from rangereg_ros.core.nonrigid import analyze_motion
from rangereg_ros.eval.crosscheck import KissIcpCrosscheck
from rangereg_ros.odometry import guess_from_increment, ScanPipeline
from rangereg_ros.core.types import ConfigError, RegistrationError
from rangereg_ros import messages
from rangereg_ros.odometry import diagnostics
from rangereg_ros.odometry.frames import (BaseTracker, check_frames, frame_name, FrameError,
                                          registration_covariance, rigid_transform)
from rangereg_ros.odometry.node_config import Configs, NODE_SPECS, ParameterSchema, READ_ONLY
from rangereg_ros.ros.parameters import current_values, declare_all, declare_preset
from rangereg_ros.ros.tf_io import make_extrinsics, MISSING_TF2_MSGS, TfBroadcaster
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, qos_profile_sensor_data,
                       ReliabilityPolicy)
from rclpy.task import Future
from sensor_msgs.msg import LaserScan, PointCloud2
from std_msgs.msg import Float64, Header
from std_srvs.srv import Trigger
from threadpoolctl import threadpool_limits
from visualization_msgs.msg import Marker, MarkerArray

NODE_NAME = 'scan_aligner'
#: ~/map: late subscribers get the prior map (published once per model).
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


class ScanAligner(Node):
    """Track a range sensor with the core ICP; see the module docstring for the interface."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._lock = threading.RLock()          # guards the pipeline and the trajectory
        self._cv = threading.Condition()        # guards the pending-message slot
        self._pending: deque = deque()      # scans waiting for the worker, oldest first
        self._busy = False
        self._stop = False
        self.stats: Dict[str, int] = {'received': 0, 'processed': 0, 'skipped': 0,
                                      'dropped_invalid': 0, 'failed': 0, 'degenerate': 0}
        self.last_drop_reason = ''
        self.last_result = None
        self._warned_frames = False
        # -------------------------------------------------------------- parameters
        preset = declare_preset(self, next(s for s in NODE_SPECS if s.name == 'input'))
        self.schema = ParameterSchema(preset, NODE_SPECS)
        for key in self.schema.unknown_preset_keys:
            self.get_logger().warning(f'preset {preset}: key {key} is not a parameter; ignored')
        values = declare_all(self, self.schema, READ_ONLY)
        self.configs: Configs = self.schema.build(values)   # ConfigError stops start-up
        _check_frames(self.configs)
        # the pose is published before the local map takes the scan (_handle)
        self.pipeline = ScanPipeline(self.configs.registration, self.configs.pipeline,
                                     defer_map_update=True)
        self._map_update_s: Optional[float] = None
        self._crosscheck: Optional[KissIcpCrosscheck] = None
        self._crosscheck_T = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        n = self.configs.node
        # Load the compiled kernels (from numba's disk cache, which `make` fills) before the
        # subscription exists, so that a subscriber count > 0 means scans are taken at once;
        # a cold cache compiles them here, once (about 10-30 s).
        self.get_logger().info(f'numba kernels ready in {kernels.warm_up():.2f} s')
        # -------------------------------------------------------------- interface
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=int(n['qos.depth']),
            reliability=ReliabilityPolicy.RELIABLE if n['qos.reliability'] == 'reliable'
            else qos_profile_sensor_data.reliability,
            durability=qos_profile_sensor_data.durability)
        if n['input'] == 'laser_scan':
            self._sub = self.create_subscription(LaserScan, 'scan', self._offer, qos)
        else:
            self._sub = self.create_subscription(PointCloud2, 'points', self._offer, qos)
        self._pose_pub = self.create_publisher(PoseStamped, '~/pose', 10)
        self._odom_pub = self.create_publisher(Odometry, '~/odometry', 10)
        self._path_pub = self.create_publisher(Path, '~/path', 1)
        self._rmse_pub = self.create_publisher(Float64, '~/residual', 10)
        self._res_pub = self.create_publisher(PointCloud2, '~/residuals', 1)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._cc_pose_pub = self.create_publisher(PoseStamped, '~/crosscheck/pose', 10)
        self._cc_dev_pub = self.create_publisher(Float64, '~/crosscheck/deviation', 10)
        self._path: deque = deque(maxlen=int(n['path.max_length']))
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_service(Trigger, '~/save_map', self._on_save_map)
        self._odom_buf: deque = deque(maxlen=400)
        self._odom_at_last_scan = None
        if n['initial_guess.topic']:
            self.create_subscription(Odometry, n['initial_guess.topic'], self._on_odom, 50)
        self._diag_last = 0.0
        self._diag_level = diagnostics.OK
        self._last_error = ''
        self._last_elapsed = 0.0
        self._crosscheck_dev = None
        # motion analysis (~/analyze_motion)
        self._prev_scan: Optional[Tuple[np.ndarray, np.ndarray]] = None   # (T_odom_sensor, pts)
        self._last_scan: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self._motion_busy = False
        self._field_pub = self.create_publisher(PointCloud2, '~/motion_field', 1)
        self._marker_pub = self.create_publisher(MarkerArray, '~/motion_markers', 1)
        self.create_service(Trigger, '~/analyze_motion', self._on_analyze_motion)
        # frames and TF
        self._tracker = BaseTracker(self.configs.pipeline.reference == 'model',
                                    n['covariance.min_variance'])
        self.extrinsics = make_extrinsics(self)
        self._tf = TfBroadcaster(self)
        if not self._tf.available:
            self.get_logger().warning(f'{MISSING_TF2_MSGS}: no /tf output and no extrinsic '
                                      f'from /tf_static')
        self.extrinsic: Optional[np.ndarray] = None      # T_base_sensor of the last scan
        self._extrinsic_deadline: Dict[Tuple[str, str], float] = {}
        self._extrinsic_missing: set = set()     # pairs published with identity (warned)
        self._extrinsic_seen: Dict[Tuple[str, str], np.ndarray] = {}
        self._seed: Optional[np.ndarray] = None  # T_map_base from /initialpose, next scan
        self.initialpose_rejected: List[str] = []
        self._T_out_ref = np.eye(4)              # pipeline frame -> published frame
        self.create_subscription(PoseWithCovarianceStamped, '/initialpose',
                                 self._on_initialpose, 10)
        self._map_pub = self.create_publisher(PointCloud2, '~/map', LATCHED_QOS)
        self._local_map_pub = self.create_publisher(PointCloud2, '~/local_map', 1)
        self._local_map_last = -float('inf')
        self._publish_prior_map()
        self._worker = threading.Thread(target=self._work, name='scan_aligner_worker',
                                        daemon=True)
        self._worker.start()
        age = process_age_s()
        self.get_logger().info(
            f'aligning {"scan" if n["input"] == "laser_scan" else "points"} to '
            f'{self.configs.pipeline.reference} with {self.configs.registration!r}; ready'
            + (f' {age:.2f} s after the process started' if age is not None else ''))

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        values = current_values(self, self.schema)
        for p in params:
            if p.name == 'preset':
                return SetParametersResult(successful=False, reason='preset is read-only')
            if p.name in values:
                values[p.name] = [] if p.type_ == p.Type.NOT_SET else p.value
        try:
            self._candidate = self.schema.build(values)
            _check_frames(self._candidate)
            if self._candidate.pipeline.reference == 'model' and (
                    self._candidate.pipeline.model_path != self.configs.pipeline.model_path
                    or self.configs.pipeline.reference != 'model'):
                self._candidate_model = load_model(self._candidate.pipeline.model_path)
            else:
                self._candidate_model = None
        except (ConfigError, ValueError, OSError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params) -> None:
        cand = getattr(self, '_candidate', None)
        if cand is None:
            return
        with self._lock:
            old = self.configs
            self.configs = cand
            if self._candidate_model is not None:
                self.pipeline._model = self._candidate_model
            if cand.registration is not old.registration or cand.pipeline != old.pipeline:
                if self.pipeline.reconfigure(cand.registration, cand.pipeline):
                    self._reset_trajectory()
                    self.get_logger().info('reference changed: tracking restarted')
                    self._tracker = BaseTracker(cand.pipeline.reference == 'model',
                                                cand.node['covariance.min_variance'])
                    self._publish_prior_map()
            self._tracker.min_variance = float(cand.node['covariance.min_variance'])
            if cand.node['map_frame'] != old.node['map_frame']:
                self._publish_prior_map()
            if self._path.maxlen != int(cand.node['path.max_length']):
                self._path = deque(self._path, maxlen=int(cand.node['path.max_length']))
            if not cand.node['crosscheck.kiss_icp']:
                self._crosscheck = None
        self._candidate = None

    # ------------------------------------------------------------------ input
    def _offer(self, msg) -> None:
        """Subscription callback: queue the message; beyond ``max_pending`` the oldest goes."""
        with self._cv:
            self.stats['received'] += 1
            self._pending.append(msg)
            while len(self._pending) > int(self.configs.node['max_pending']):
                self._pending.popleft()
                self.stats['skipped'] += 1
            self._cv.notify()

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                msg = self._pending.popleft()
                self._busy = True
            try:
                self._handle(msg)
            except Exception as err:   # never let the worker die on one message
                self._drop(f'unexpected error on a scan: {type(err).__name__}: {err}',
                           'failed')
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Block until no message is pending or being processed (tests, benchmarks)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._pending or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def _drop(self, reason: str, counter: str = 'dropped_invalid') -> None:
        self.stats[counter] += 1
        self.last_drop_reason = reason
        self._last_error = reason
        self.get_logger().warning(f'scan dropped: {reason}', throttle_duration_sec=5.0)

    def _decode(self, msg) -> messages.CloudData:
        if isinstance(msg, LaserScan):
            return messages.scan_to_points(msg)
        return messages.cloud_to_points(msg, with_times=self.configs.pipeline.deskew)

    def _on_odom(self, msg: Odometry) -> None:
        try:
            T = messages.pose_to_matrix(msg.pose.pose)
        except ValueError:
            return
        self._odom_buf.append((messages.stamp_to_sec(msg.header.stamp), T))

    def _odom_at(self, stamp: float):
        """Latest wheel-odometry pose at or before ``stamp`` (within max_age)."""
        best = None
        for t, T in list(self._odom_buf):
            if t <= stamp + 1e-6 and (best is None or t > best[0]):
                best = (t, T)
        if best is None or stamp - best[0] > self.configs.node['initial_guess.max_age']:
            return None
        return best[1]

    def _handle(self, msg) -> None:
        n = self.configs.node
        t_start = time.perf_counter()
        kind = 'LaserScan' if isinstance(msg, LaserScan) else 'PointCloud2'
        try:
            data = self._decode(msg)
            if data.num_raw > n['max_input_points']:
                raise ValueError(f'{data.num_raw} points exceed max_input_points '
                                 f'{n["max_input_points"]}')
        except (ValueError, TypeError, AttributeError) as err:
            self._drop(f'malformed {kind}: {err}')
            return
        if data.points.shape[0] == 0 and data.num_raw > 0:
            self._drop(f'{kind} at {data.stamp_s:.3f} s: all {data.num_raw} points are NaN or inf')
            return
        frame = data.frame_id
        if not frame:
            frame = n['sensor_frame'] or 'sensor'
            if not self._warned_frames:
                self._warned_frames = True
                self.get_logger().warning(f'{kind} has an empty frame_id; using {frame!r}')
        X = self._extrinsic_for(frame)
        if self._stop:
            return
        with self._lock:
            if self._seed is not None and self.configs.pipeline.reference == 'model':
                self.pipeline.reseed(self._seed @ X)
                self._tracker.reseed()
                self._seed = None
            odom_now = self._odom_at(data.stamp_s) if n['initial_guess.topic'] else None
            guess = None
            if odom_now is not None and self._odom_at_last_scan is not None \
                    and self.pipeline.initialized:
                guess = guess_from_increment(
                    self.pipeline.pose, self._odom_at_last_scan, odom_now,
                    pose_from_xyzrpy(n['initial_guess.sensor_in_base']))
            try:
                res = self.pipeline.process(data.points, data.stamp_s, times=data.times,
                                            guess_T_odom_sensor=guess)
            except ValueError as err:
                self._drop(f'{kind} at {data.stamp_s:.3f} s: {err}')
                return
            except RegistrationError as err:
                self._drop(f'alignment failed at {data.stamp_s:.3f} s: {err}', 'failed')
                self._publish_diagnostics(None, force=True)
                return
            if odom_now is not None:
                self._odom_at_last_scan = odom_now
            base = self._tracker.update(
                res.stamp_s, res.T_odom_sensor, X,
                registration_covariance(res, self.configs.pipeline.reference))
            self.extrinsic = X
            self._T_out_ref = base.T_out_ref
            self.stats['processed'] += 1
            self.stats['degenerate'] += bool(res.degenerate_directions)   # prior along them
            self.last_result = res
            self._last_error = ''
            # kept in the sensor frame with its pose; ~/analyze_motion transforms on demand
            self._prev_scan = self._last_scan
            self._last_scan = (res.T_odom_sensor, res.points)
            cc = None
            if n['crosscheck.kiss_icp']:
                cc = self._run_crosscheck(res, data.points, data.times)
        self._publish(msg.header, frame, res, base, cc, time.perf_counter() - t_start)
        with self._lock:                # off the latency path: after the pose is out
            self._map_update_s = self.pipeline.flush_map()

    def _run_crosscheck(self, res, points, times):
        """Run kiss-icp on the raw decoded scan (it filters ranges and deskews itself)."""
        n, p = self.configs.node, self.configs.pipeline
        points = np.asarray(points, dtype=np.float64)
        ok = np.isfinite(points).all(axis=1)
        if times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            ok &= np.isfinite(times)
            times = times[ok]
        points = points[ok]
        try:
            if self._crosscheck is None:
                self._crosscheck = KissIcpCrosscheck(
                    max_range=p.max_range, min_range=p.min_range,
                    voxel_size=n['crosscheck.voxel_size'] or None,
                    deskew=p.deskew and times is not None)
            T, dt, _ = self._crosscheck.update(points, res.T_odom_sensor,
                                               times if p.deskew else None)
        except (ConfigError, RuntimeError, ValueError) as err:
            self._last_error = f'crosscheck: {err}'
            return None
        self._crosscheck_dev = dt
        return T, dt

    # ------------------------------------------------------------------ output
    def _publish(self, in_header, frame: str, res, base, cc, elapsed: float) -> None:
        n = self.configs.node
        odom_frame = n['odom_frame']
        base_frame = frame_name(n['base_frame']) or frame
        localization = base.T_map_base is not None
        pose_frame = n['map_frame'] if localization else odom_frame
        T_pose = base.T_map_base if localization else base.T_odom_base
        # the instant the pose is defined at: the header stamp, or the sweep's middle for a
        # deskewed scan (ScanPipeline.process), which never goes back past the last one
        stamp = in_header.stamp if res.stamp_s == messages.stamp_to_sec(in_header.stamp) \
            else messages.sec_to_stamp(res.stamp_s)
        if n['publish_tf']:
            if n['invert_tf']:
                tfs = [(base_frame, odom_frame, invert(base.T_odom_base))]
                if localization:
                    tfs.append((odom_frame, n['map_frame'], invert(base.T_map_odom)))
            else:
                tfs = [(odom_frame, base_frame, base.T_odom_base)]
                if localization:
                    tfs.append((n['map_frame'], odom_frame, base.T_map_odom))
            self._tf.send(stamp, tfs)
        ps = PoseStamped()
        ps.header.stamp = stamp
        ps.header.frame_id = pose_frame
        messages.matrix_to_pose(T_pose, ps.pose)
        self._pose_pub.publish(ps)
        od = Odometry()
        od.header.stamp = stamp
        od.header.frame_id = odom_frame
        od.child_frame_id = base_frame
        messages.matrix_to_pose(base.T_odom_base, od.pose.pose)
        od.pose.covariance = [float(v) for v in base.pose_covariance.reshape(-1)]
        od.twist.covariance = [float(v) for v in base.twist_covariance.reshape(-1)]
        if base.twist is not None:
            tw = od.twist.twist
            tw.linear.x, tw.linear.y, tw.linear.z = (float(v) for v in base.twist[:3])
            tw.angular.x, tw.angular.y, tw.angular.z = (float(v) for v in base.twist[3:])
        self._odom_pub.publish(od)
        with self._lock:
            self._path.append(ps)
            poses = list(self._path)
        # rclpy converts every pose of a Path in Python on each publish, and ~/residuals holds
        # every matched point, so both are only built when someone listens
        if self._path_pub.get_subscription_count() > 0:
            path = Path()
            path.header = ps.header
            path.poses = poses
            self._path_pub.publish(path)
        self._rmse_pub.publish(Float64(data=float(res.rmse)))
        if self._res_pub.get_subscription_count() > 0:
            rc = res.residual_cloud()
            self._res_pub.publish(messages.points_to_cloud(
                transform_points(base.T_out_ref, rc[:, :3]),
                Header(stamp=stamp, frame_id=pose_frame), residual=rc[:, 3], weight=rc[:, 4]))
        self._publish_local_map(stamp, odom_frame, base)
        if cc is not None:
            cps = PoseStamped()
            cps.header = ps.header
            X = self.extrinsic
            T_cc = cc[0] @ invert(X) if localization else X @ cc[0] @ invert(X)
            messages.matrix_to_pose(T_cc, cps.pose)
            self._cc_pose_pub.publish(cps)
            self._cc_dev_pub.publish(Float64(data=float(cc[1])))
        self._last_elapsed = elapsed
        self._publish_diagnostics(res)

    def _publish_local_map(self, stamp, odom_frame: str, base) -> None:
        """~/local_map in odometry mode, only while subscribed, at most once a period."""
        if base.T_map_base is not None or self._local_map_pub.get_subscription_count() == 0:
            return
        now = time.monotonic()
        if now - self._local_map_last < self.configs.node['visualization.local_map_period']:
            return
        self._local_map_last = now
        with self._lock:
            pts = self.pipeline.map_points()
        self._local_map_pub.publish(messages.points_to_cloud(
            transform_points(base.T_out_ref, pts), Header(stamp=stamp, frame_id=odom_frame)))

    def _publish_prior_map(self) -> None:
        """~/map: the prior map (reference: model) in map_frame, once (transient-local)."""
        if self.configs.pipeline.reference != 'model':
            return
        header = Header(stamp=self.get_clock().now().to_msg(),
                        frame_id=self.configs.node['map_frame'])
        self._map_pub.publish(messages.points_to_cloud(self.pipeline.map_points(), header))

    # ------------------------------------------------------------------ frames
    def _extrinsic_for(self, sensor_frame: str) -> np.ndarray:
        """
        ``T_base_sensor`` from /tf_static; the first scan of a frame pair waits for it.

        After ``extrinsic.timeout`` without it, identity with one warning naming the pair; a
        transform that arrives later is used from then on (with one more warning).
        """
        n = self.configs.node
        base, sensor = frame_name(n['base_frame']), frame_name(sensor_frame)
        if not base or base == sensor:
            return np.eye(4)
        pair = (base, sensor)
        T = self.extrinsics.lookup(base, sensor)
        if T is None and pair not in self._extrinsic_missing:
            wait = n['extrinsic.timeout'] if self.extrinsics.available else 0.0
            deadline = self._extrinsic_deadline.setdefault(pair, time.monotonic() + wait)
            T = self.extrinsics.wait(base, sensor, deadline, lambda: self._stop)
            if T is None and not self._stop:
                self._extrinsic_missing.add(pair)
                self.get_logger().warning(
                    f'no transform {base} -> {sensor} within extrinsic.timeout '
                    f'({n["extrinsic.timeout"]} s): {self.extrinsics.explain(base, sensor)}; '
                    f'using identity (the {sensor} pose is published as {base})')
        if T is None:
            return np.eye(4)
        if pair in self._extrinsic_missing:
            self._extrinsic_missing.discard(pair)
            self.get_logger().warning(f'transform {base} -> {sensor} arrived after the '
                                      f'timeout; used from now on (the base pose jumps)')
        seen = self._extrinsic_seen.get(pair)
        if seen is None or not np.allclose(seen, T, atol=1e-9):
            self._extrinsic_seen[pair] = T
            xyz = ', '.join(f'{v:.4g}' for v in T[:3, 3])
            self.get_logger().info(f'extrinsic {base} -> {sensor}: translation [{xyz}] m '
                                   f'({self.extrinsics.backend})')
        return T

    def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        """Re-seed localisation at the given base pose (applied to the next scan)."""
        n = self.configs.node
        try:
            if self.configs.pipeline.reference != 'model':
                raise FrameError('reference is not model (odometry has no map to localise in)')
            frame, want = frame_name(msg.header.frame_id), frame_name(n['map_frame'])
            if frame != want:
                raise FrameError(f'frame {frame!r} is not map_frame {want!r}')
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            T = rigid_transform((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), 'pose')
            if not np.isfinite(np.asarray(msg.pose.covariance, dtype=float)).all():
                raise FrameError('covariance has NaN or inf')
        except FrameError as err:
            self.initialpose_rejected.append(str(err))
            del self.initialpose_rejected[:-20]
            self.get_logger().warning(f'/initialpose ignored: {err}')
            return
        with self._lock:
            self._seed = T
        self.get_logger().info(f'/initialpose: re-seeding at x {T[0, 3]:.3f} y {T[1, 3]:.3f} '
                               f'z {T[2, 3]:.3f} m in {want} from the next scan')

    def _publish_diagnostics(self, res, force: bool = False) -> None:
        n = self.configs.node
        d = diagnostics.diagnose(
            res, diagnostics.Thresholds.from_params(n), counters=self.stats,
            last_error=self._last_error, processing_time_s=self._last_elapsed,
            map_points=len(self.pipeline.map),
            crosscheck_deviation=self._crosscheck_dev if n['crosscheck.kiss_icp'] else None,
            map_update_s=self._map_update_s)
        now = time.monotonic()
        if not diagnostics.due(d.level, self._diag_level, now - self._diag_last,
                               n['diagnostics.period'], force):
            return
        self._diag_last, self._diag_level = now, d.level
        status = DiagnosticStatus()
        status.name = f'{self.get_name()}: scan alignment'
        status.hardware_id = self.get_fully_qualified_name()
        status.level = bytes([d.level]) if isinstance(status.level, bytes) else d.level
        status.message = d.message
        status.values = [KeyValue(key=k, value=str(v)) for k, v in d.values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [status]
        self._diag_pub.publish(arr)

    # ------------------------------------------------------------------ services
    def _reset_trajectory(self) -> None:
        self._path.clear()
        self._tracker.reset()
        self._seed = None
        self._odom_at_last_scan = None
        self._prev_scan = self._last_scan = None
        self.last_result = None
        if self._crosscheck is not None:
            self._crosscheck.reset()
        self._crosscheck_dev = None

    def _on_reset(self, request, response):
        with self._lock:
            self.pipeline.reset()
            self._reset_trajectory()
        response.success = True
        response.message = 'tracking reset; the next scan starts at initial_pose'
        return response

    def _on_save_map(self, request, response):
        path = self.configs.node['save_map.path']
        with self._lock:
            try:
                count = self.pipeline.save_map(path)
            except (ValueError, OSError) as err:
                response.success = False
                response.message = f'cannot save the map to {path}: {err}'
                return response
        response.success = True
        response.message = f'wrote {count} points to {path}'
        return response

    async def _on_analyze_motion(self, request, response):
        """Analyse the nonrigid motion off the executor thread."""
        with self._lock:
            if self._motion_busy:
                response.success = False
                response.message = 'an analysis is already running'
                return response
            after = _in_odom(self._last_scan, self._T_out_ref)
            if self.configs.node['motion.reference'] == 'model':
                if self.configs.pipeline.reference != 'model':
                    response.success = False
                    response.message = 'motion.reference is model but reference is not model'
                    return response
                before = transform_points(self._T_out_ref, self.pipeline.map_points())
            else:
                before = _in_odom(self._prev_scan, self._T_out_ref)
            if before is None or after is None or len(before) < 10 or len(after) < 10:
                response.success = False
                response.message = ('not enough data: ~/analyze_motion needs two aligned '
                                    'scans (or the model and one scan)')
                return response
            self._motion_busy = True
            cap = int(self.configs.node['motion.max_points'])
            before = before[::max(1, -(-len(before) // cap))]
            after = after[::max(1, -(-len(after) // cap))]
            stamp = self.get_clock().now().to_msg()
            cfg = self.configs.motion
        # the analysis runs in its own thread; the coroutine yields to the executor until the
        # future completes (its done callback wakes the executor), so neither the executor nor
        # the scan worker waits on it
        future = Future(executor=self.executor)
        future.add_done_callback(lambda _: None)

        def run() -> None:
            try:
                future.set_result(analyze_motion(before, after, cfg))
            except Exception as err:   # reported in the response
                future.set_result(err)

        threading.Thread(target=run, name='analyze_motion', daemon=True).start()
        try:
            result = await future
        finally:
            self._motion_busy = False
        if isinstance(result, Exception):
            response.success = False
            response.message = f'analysis failed: {type(result).__name__}: {result}'
            return response
        self._publish_motion(result, stamp)
        response.success = True
        response.message = json.dumps(result.summary())
        return response

    def _publish_motion(self, result, stamp) -> None:
        n = self.configs.node
        frame = n['map_frame'] if self.configs.pipeline.reference == 'model' else n['odom_frame']
        cloud = messages.make_cloud(result.fields(), dtype=np.float32)
        cloud.header.stamp = stamp
        cloud.header.frame_id = frame
        self._field_pub.publish(cloud)
        self._marker_pub.publish(messages.motion_markers(
            result.points, result.displacement, stamp, frame,
            int(self.configs.node['motion.max_markers']), MarkerArray, Marker, Point))

    def destroy_node(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=10.0)
        super().destroy_node()


def _in_odom(scan: Optional[Tuple[np.ndarray, np.ndarray]],
             T_out_ref: np.ndarray) -> Optional[np.ndarray]:
    """Transform a stored (T_odom_sensor, sensor-frame points) scan into the output frame."""
    if scan is None:
        return None
    T_odom_sensor, points = scan
    return transform_points(T_out_ref @ T_odom_sensor, points)


def _check_frames(configs: Configs) -> None:
    n = configs.node
    try:
        check_frames(n['odom_frame'], n['base_frame'], n['map_frame'],
                     configs.pipeline.reference == 'model')
    except FrameError as err:
        raise ConfigError(str(err)) from None


def process_age_s() -> Optional[float]:
    """
    Return the seconds since this process started (Linux ``/proc``; None elsewhere).

    The node logs it when it is subscribed and ready, so that its own start-up (imports,
    parameters, the kernels' load) can be told apart from the time DDS discovery takes.
    """
    try:
        with open('/proc/self/stat') as f:
            after_name = f.read().rsplit(')', 1)[1].split()
        with open('/proc/uptime') as f:
            uptime = float(f.read().split()[0])
        # starttime is field 22 of stat(5), in clock ticks after boot; fields 3.. follow the
        # parenthesised command name
        return uptime - int(after_name[19]) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


def main(args: Optional[List[str]] = None) -> int:
    """Entry point (``ros2 run rangereg_ros scan_aligner``)."""
    if not (os.environ.get('OPENBLAS_NUM_THREADS') or os.environ.get('OMP_NUM_THREADS')):
        # The node's products are tall and thin ((N, 3) @ (3, 3), 6x6 normal equations), which
        # BLAS threads do not speed up, while their spinning competes with the executor and
        # the sensor driver for the cores. numpy's and scipy's BLAS are loaded by now.
        threadpool_limits(limits=1, user_api='blas')
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = ScanAligner()
        except (ConfigError, ValueError, OSError) as err:
            print(f'scan_aligner: error: {err}', file=sys.stderr)
            return 2
        # The worker's numpy calls release the GIL, and the executor threads wake on every DDS
        # event; with Python's default 5 ms switch interval the worker waited up to 5 ms to
        # get the GIL back after each release, and scans took 0.3-0.9 s in bursts (10-50 of
        # 1200-3000 skipped in bench/node_throughput.py; 0 with 0.2 ms, see the README).
        sys.setswitchinterval(float(node.configs.node['python.switch_interval']))
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
