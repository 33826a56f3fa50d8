"""Launch-free tests of the scan_aligner node: in-process context, executor and parameters."""

from __future__ import annotations

import json
import math
import time

from conftest import assert_transform_close, CONFIG_DIR, DATA_DIR, pose
from conftest import room_scan as box_scan
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
import numpy as np
import pytest
from rangereg_ros.core.geometry import invert, transform_points
from rangereg_ros.core.geometry import pose_from_xyzrpy
from rangereg_ros.core.io import write_ply
from rangereg_ros.odometry import ScanPipeline
from rangereg_ros.core.types import ConfigError
from rangereg_ros import messages
from rangereg_ros.ros.scan_aligner import ScanAligner
from rangereg_ros.ros.tf_io import fill_transform, STATIC_QOS, tf_message
from rangereg_ros.ros.tf_io import transform_to_matrix
from rcl_interfaces.msg import ParameterType
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan, PointCloud2, PointField
from std_msgs.msg import Float64, Header
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray
import yaml

NS = '/test_node'
OUTDOOR = DATA_DIR / 'koide3_gicp_outdoor_pair'
# no /tf_static in most tests: identity extrinsic at once (base_link poses = sensor poses)
FAST = [Parameter('preset', value='point_to_plane'), Parameter('diagnostics.period', value=0.0),
        Parameter('extrinsic.timeout', value=0.0)]


# --------------------------------------------------------------------------- scenes
def read_pcd(path):
    raw = path.read_bytes()
    start = raw.index(b'DATA binary\n') + len(b'DATA binary\n')
    header = raw[:start].decode()
    n = int(next(ln for ln in header.splitlines() if ln.startswith('POINTS')).split()[1])
    arr = np.frombuffer(raw[start:], dtype=[('x', '<f4'), ('y', '<f4'), ('z', '<f4'),
                                            ('i', '<f4')], count=n)
    return np.column_stack([arr['x'], arr['y'], arr['z']]).astype(np.float64)


def room(rng, n=6000):
    """Points on a 16 x 12 x 4 m room with a pillar and a ramp (world frame)."""
    k = n // 8
    u = rng.uniform
    parts = [np.column_stack([u(-8, 8, k), u(-6, 6, k), np.zeros(k)]),
             np.column_stack([u(-8, 8, k), u(-6, 6, k), np.full(k, 4.0)]),
             np.column_stack([np.full(k, -8.0), u(-6, 6, k), u(0, 4, k)]),
             np.column_stack([np.full(k, 8.0), u(-6, 6, k), u(0, 4, k)]),
             np.column_stack([u(-8, 8, k), np.full(k, -6.0), u(0, 4, k)]),
             np.column_stack([u(-8, 8, k), np.full(k, 6.0), u(0, 4, k)]),
             np.column_stack([np.full(k, 3.0) + u(0, 1, k).round(), u(1, 2, k), u(0, 4, k)]),
             np.column_stack([u(-6, -2, k), u(-5, -1, k), np.zeros(k)])]
    parts[-1][:, 2] = 0.3 * (parts[-1][:, 0] + 6)
    return np.concatenate(parts)


def sensor_pose(i):
    return pose_from_xyzrpy([0.15 * i, 0.05 * i, 1.2, 0.0, 0.0, 0.02 * i])


def room_scan(i, rng):
    return transform_points(invert(sensor_pose(i)), room(rng)) + rng.normal(0, 0.003, (6000, 3))


def header(stamp_s, frame='lidar'):
    h = Header(frame_id=frame)
    h.stamp = messages.sec_to_stamp(stamp_s)
    return h


def cloud(points, stamp_s, frame='lidar'):
    return messages.points_to_cloud(points, header(stamp_s, frame))


# --------------------------------------------------------------------------- harness
class Harness:
    def __init__(self, context, overrides=(), namespace=NS):
        self.node = ScanAligner(context=context, namespace=namespace,
                                parameter_overrides=list(overrides))
        self.probe = rclpy.create_node('probe', namespace=namespace, context=context,
                                       start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.got = {k: [] for k in ('pose', 'odometry', 'path', 'residual', 'residuals',
                                    'diagnostics', 'cc_pose', 'cc_dev', 'field', 'markers')}
        base = f'{namespace}/scan_aligner'
        for key, typ, topic in [('pose', PoseStamped, '~/pose'), ('odometry', Odometry,
                                                                  '~/odometry'),
                                ('path', Path, '~/path'), ('residual', Float64, '~/residual'),
                                ('residuals', PointCloud2, '~/residuals'),
                                ('cc_pose', PoseStamped, '~/crosscheck/pose'),
                                ('cc_dev', Float64, '~/crosscheck/deviation'),
                                ('field', PointCloud2, '~/motion_field'),
                                ('markers', MarkerArray, '~/motion_markers')]:
            self.probe.create_subscription(typ, base + topic[1:], self.got[key].append, 50)
        self.probe.create_subscription(DiagnosticArray, '/diagnostics',
                                       self.got['diagnostics'].append, 50)
        self.got['tf'] = []
        self.probe.create_subscription(TFMessage, '/tf', self.got['tf'].append, 100)
        self.points_pub = self.probe.create_publisher(PointCloud2, f'{namespace}/points', 10)
        self.scan_pub = self.probe.create_publisher(LaserScan, f'{namespace}/scan', 10)
        self.spin_until(lambda: self.points_pub.get_subscription_count() > 0
                        or self.scan_pub.get_subscription_count() > 0)

    def spin_until(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'timed out waiting for the node'
            self.executor.spin_once(timeout_sec=0.02)

    def feed(self, msg):
        """Publish one message and wait until the node has handled it."""
        before = self.node.stats['received']
        (self.scan_pub if isinstance(msg, LaserScan) else self.points_pub).publish(msg)
        self.spin_until(lambda: self.node.stats['received'] > before)
        # spin while the node works (it may wait for /tf_static, which needs the executor)
        self.spin_until(lambda: self.node.wait_idle(0.0), timeout=30.0)
        self.spin_until(lambda: True)
        for _ in range(5):
            self.executor.spin_once(timeout_sec=0.01)

    def feed_pose(self, msg):
        n = len(self.got['pose'])
        self.feed(msg)
        self.spin_until(lambda: len(self.got['pose']) > n)
        return messages.pose_to_matrix(self.got['pose'][-1].pose)

    def call(self, name, timeout=30.0):
        client = self.probe.create_client(Trigger, f'{NS}/scan_aligner/{name}')
        self.spin_until(lambda: client.service_is_ready())
        future = client.call_async(Trigger.Request())
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), f'{name} did not answer'
        return future.result()

    def close(self):
        self.executor.shutdown()
        self.probe.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def context():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture
def make(context):
    made = []

    def factory(overrides=()):
        h = Harness(context, overrides)
        made.append(h)
        return h
    yield factory
    for h in made:
        h.close()


# --------------------------------------------------------------------------- real data
@pytest.mark.parametrize('reference', ['previous', 'local_map'])
def test_outdoor_lidar_pair_pose_matches_ground_truth(make, reference):
    target, source = read_pcd(OUTDOOR / '251370668.pcd'), read_pcd(OUTDOOR / '251371071.pcd')
    T_gt = np.loadtxt(OUTDOOR / 'T_target_source.txt')
    # base_frame '' publishes the scan frame's own pose (no extrinsic needed)
    h = make([Parameter('reference', value=reference), Parameter('base_frame', value=''),
              Parameter('diagnostics.period', value=0.0)])
    T0 = h.feed_pose(cloud(target, 100.0))
    np.testing.assert_allclose(T0, np.eye(4), atol=1e-12)
    T1 = h.feed_pose(cloud(source, 100.1))
    # the two published references disagree by 1.9 cm / 0.22 deg (PROVENANCE.md); the default
    # preset lands 0.9-1.3 cm / 0.64-0.78 deg from small_gicp's (small_gicp's own test allows
    # 0.2 m / 2.5 deg)
    assert_transform_close(T1, T_gt, 0.05, 1.0)
    pose = h.got['pose'][-1]
    assert pose.header.frame_id == 'odom'
    assert messages.stamp_to_sec(pose.header.stamp) == pytest.approx(100.1)
    h.spin_until(lambda: len(h.got['residuals']) >= 2 and len(h.got['diagnostics']) >= 2
                 and len(h.got['residual']) >= 2 and len(h.got['path']) >= 2)
    reg = h.node.last_result.registration
    assert h.got['residual'][-1].data == pytest.approx(reg.rmse) and 0 < reg.rmse < 0.5
    res = h.got['residuals'][-1]
    assert [f.name for f in res.fields] == ['x', 'y', 'z', 'residual', 'weight']
    assert res.width == reg.num_correspondences >= 0.5 * reg.num_source_samples > 300
    cols = messages.cloud_fields(res, ['x', 'y', 'z', 'residual', 'weight'])
    np.testing.assert_allclose(np.sqrt(np.mean(cols['residual'].astype(float) ** 2)),
                               reg.rmse, rtol=1e-4)
    assert np.all(cols['weight'] >= 0)
    od = h.got['odometry'][-1]
    assert od.child_frame_id == 'lidar'
    cov = np.array(od.pose.covariance).reshape(6, 6)
    assert np.all(np.diag(cov) > 0) and np.allclose(cov, cov.T)
    # twist: the motion over the 0.1 s interval
    assert od.twist.twist.linear.x == pytest.approx(T_gt[0, 3] / 0.1, abs=0.6)
    assert len(h.got['path'][-1].poses) == 2
    status = h.got['diagnostics'][-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values['processed'] == '2' and float(values['rmse_m']) == pytest.approx(reg.rmse)
    assert {'fitness', 'iterations', 'converged', 'condition_number', 'processing_time_ms',
            'skipped'} <= set(values)


def test_synthetic_sequence_tracks_known_motion_against_local_map(make, rng):
    h = make(FAST)
    for i in range(6):
        T = h.feed_pose(cloud(room_scan(i, rng), 10.0 + 0.1 * i))
        # poses are the sensor in the odom frame = the first sensor pose
        assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(i), 0.01, 0.1)
    assert h.node.stats['processed'] == 6 and len(h.node.pipeline.map) > 1000


# --------------------------------------------------------------------------- parameters
def test_every_core_parameter_is_declared_with_type_and_description(make):
    h = make(FAST)
    node = h.node
    for spec in node.schema.specs:
        assert node.has_parameter(spec.name), spec.name
        desc = node.describe_parameter(spec.name)
        assert desc.description, spec.name
    assert set(node.configs.registration.flatten()) <= {s.name for s in node.schema.specs}
    types = {n: node.describe_parameter(n).type for n in ('rejection.methods', 'schedule.scales')}
    assert types == {'rejection.methods': ParameterType.PARAMETER_STRING_ARRAY,
                     'schedule.scales': ParameterType.PARAMETER_DOUBLE_ARRAY}
    assert node.describe_parameter('local_map.voxel_size').floating_point_range[0].from_value \
        == pytest.approx(1e-3)
    assert node.describe_parameter('input').read_only
    # the preset's values are the defaults of the declared parameters
    assert node.get_parameter('metric').value == 'point_to_plane'


def test_explicit_parameters_override_the_preset(make):
    h = make([Parameter('preset', value='point_to_point'), Parameter('solver', value='svd'),
              Parameter('rejection.trimmed.ratio', value=0.8), Parameter('max_range', value=40)])
    cfg = h.node.configs
    assert cfg.registration.metric == 'point_to_point'              # from the preset
    assert cfg.registration.rejection.options['trimmed'].ratio == 0.8  # explicit wins
    assert cfg.pipeline.max_range == 40.0                           # int given for a double


@pytest.mark.parametrize('name,value,reason', [
    ('rejection.trimmed.ratio', 1.5, 'rejection.trimmed.ratio'),
    ('metric', 'point_to_surface', "'point_to_surface'"),
    ('reference', 'keyframes', "'keyframes'"),
    ('local_map.voxel_size', -1.0, 'local_map.voxel_size'),
    ('min_range', 200.0, 'max_range'),
    ('solver', 'svd', 'svd'),                       # incompatible with point_to_plane
    ('input', 'laser_scan', 'read-only'),
    ('qos.reliability', 'sometimes', 'read-only'),
    ('python.switch_interval', 0.001, 'read-only'),   # set once, in main(), for the process
    ('diagnostics.warn_fitness', 2.0, 'diagnostics.warn_fitness'),
    ('crosscheck.threshold', -1.0, 'crosscheck.threshold'),
])
def test_bad_run_time_changes_are_refused_with_a_reason(make, name, value, reason):
    h = make(FAST)
    before = h.node.configs
    result = h.node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert reason in result.reason, result.reason
    assert h.node.configs is before


def test_good_run_time_change_is_applied_and_keeps_tracking(make, rng):
    h = make(FAST)
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    assert h.node.set_parameters([Parameter('max_range', value=30.0),
                                  Parameter('convergence.max_iterations', value=20)])[0] \
        .successful
    assert h.node.configs.pipeline.max_range == 30.0
    assert h.node.pipeline.registration_config.convergence.max_iterations == 20
    assert h.node.pipeline.initialized
    T = h.feed_pose(cloud(room_scan(1, rng), 1.1))
    assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(1), 0.01, 0.1)


@pytest.mark.parametrize('overrides,match', [
    ([Parameter('reference', value='model')], 'model_path is empty'),
    ([Parameter('reference', value='model'), Parameter('model_path', value='/nonexistent.ply')],
     'nonexistent.ply'),
    ([Parameter('metric', value='point_to_blob')], "'point_to_blob'"),
    ([Parameter('preset', value='no_such_preset')], "'no_such_preset'"),
    ([Parameter('motion_prior', value='kalman')], "'kalman'"),
])
def test_start_up_errors_name_the_problem(context, overrides, match):
    with pytest.raises((ConfigError, ValueError), match=match):
        ScanAligner(context=context, namespace=NS, parameter_overrides=overrides)


# --------------------------------------------------------------------------- services
def test_reset_restarts_tracking_at_the_initial_pose(make, rng):
    h = make(FAST + [Parameter('initial_pose', value=[1.0, 2.0, 0.0, 0.0, 0.0, 0.5])])
    T_init = pose_from_xyzrpy([1.0, 2.0, 0.0, 0.0, 0.0, 0.5])
    np.testing.assert_allclose(h.feed_pose(cloud(room_scan(0, rng), 1.0)), T_init, atol=1e-12)
    T1 = h.feed_pose(cloud(room_scan(1, rng), 1.1))
    assert_transform_close(T1, T_init @ invert(sensor_pose(0)) @ sensor_pose(1), 0.01, 0.1)
    resp = h.call('reset')
    assert resp.success and 'reset' in resp.message
    assert not h.node.pipeline.initialized and len(h.node.pipeline.map) == 0
    # after a reset the stamp may also start over
    np.testing.assert_allclose(h.feed_pose(cloud(room_scan(3, rng), 0.5)), T_init, atol=1e-12)
    h.spin_until(lambda: len(h.got['path']) >= 3)
    assert len(h.got['path'][-1].poses) == 1


def test_save_map_writes_the_local_map(make, rng, tmp_path):
    out = tmp_path / 'map.ply'
    h = make(FAST + [Parameter('save_map.path', value=str(out))])
    resp = h.call('save_map')
    assert not resp.success and 'empty' in resp.message
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    resp = h.call('save_map')
    assert resp.success, resp.message
    n = len(h.node.pipeline.map)
    head = out.read_bytes()[:200].decode('ascii', 'replace')
    assert f'element vertex {n}' in head and out.stat().st_size > 12 * n


def test_analyze_motion_service(make, rng):
    h = make(FAST + [Parameter('reference', value='previous'),
                     Parameter('motion.max_points', value=400),
                     Parameter('motion.max_centres', value=12),
                     Parameter('motion.max_fit_points', value=300),
                     Parameter('motion.iterations', value=4),
                     Parameter('motion.anneal_iterations', value=2)])
    resp = h.call('analyze_motion')
    assert not resp.success and 'two aligned scans' in resp.message
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    h.feed_pose(cloud(room_scan(1, rng), 1.1))
    resp = h.call('analyze_motion', timeout=60.0)
    assert resp.success, resp.message
    summary = json.loads(resp.message)
    assert summary['points'] == 400 and summary['mean_displacement'] >= 0
    h.spin_until(lambda: h.got['field'] and h.got['markers'])
    assert [f.name for f in h.got['field'][-1].fields] == [
        'x', 'y', 'z', 'dx', 'dy', 'dz', 'magnitude', 'dilation', 'divergence']
    assert h.got['field'][-1].width == 400 and len(h.got['markers'][-1].markers) > 1


# --------------------------------------------------------------------------- bad input
def _raw_cloud(points, stamp, **changes):
    msg = cloud(points, stamp)
    for k, v in changes.items():
        setattr(msg, k, v)
    return msg


def _bad_messages(rng):
    good = room_scan(1, rng)
    no_z = cloud(good, 10.05)
    no_z.fields = [f for f in no_z.fields if f.name != 'z']
    one_point = cloud(good[:1], 10.05)
    return {
        'empty cloud': (cloud(np.zeros((0, 3)), 10.05), 'empty scan'),
        'missing z': (no_z, 'no field(s) z'),
        'point_step too small': (_raw_cloud(good, 10.05, point_step=8), 'point_step 8'),
        'data too short': (_raw_cloud(good, 10.05, data=bytes(100)), 'data has 100 bytes'),
        'width*height overflow': (_raw_cloud(good[:10], 10.05, width=2 ** 32 - 1,
                                             height=2 ** 31), 'overflows'),
        'size beyond the data': (_raw_cloud(good[:10], 10.05, width=60000, height=30,
                                            row_step=720000), 'data has 120 bytes'),
        'row_step too small': (_raw_cloud(good[:10], 10.05, width=5, height=2, row_step=12),
                               'row_step 12 is smaller'),
        'all NaN': (cloud(np.full((500, 3), np.nan), 10.05), 'all 500 points are NaN or inf'),
        'all inf': (cloud(np.full((500, 3), np.inf), 10.05), 'all 500 points are NaN or inf'),
        'single point': (one_point, '1 valid points'),
        'collinear points': (cloud(np.outer(np.linspace(1, 20, 500), [1.0, 0.5, 0.1]), 10.05),
                             'collinear'),
        'identical points': (cloud(np.tile([[3.0, 1.0, 0.5]], (500, 1)), 10.05), 'identical'),
        'stamp goes backwards': (cloud(good, 9.5), 'does not advance'),
        'same stamp again': (cloud(good, 10.0), 'does not advance'),
    }


BAD = list(_bad_messages(np.random.default_rng(1)))


@pytest.mark.parametrize('case', BAD)
def test_bad_input_is_dropped_and_the_next_scan_aligns_as_if_it_never_came(make, case):
    rng = np.random.default_rng(7)
    scans = [room_scan(0, rng), room_scan(1, rng)]
    msg, reason = _bad_messages(np.random.default_rng(1))[case]
    h = make(FAST)
    h.feed_pose(cloud(scans[0], 10.0))
    h.feed(msg)
    assert h.node.stats['dropped_invalid'] == 1, h.node.last_drop_reason
    assert reason in h.node.last_drop_reason, h.node.last_drop_reason
    T = h.feed_pose(cloud(scans[1], 10.1))
    # the same pipeline fed only the good scans gives the identical pose
    # (the float32 points the messages carry)
    f32 = [messages.cloud_to_points(cloud(s, 0.0)).points for s in scans]
    ref = ScanPipeline(h.node.configs.registration, h.node.configs.pipeline)
    ref.process(f32[0], 10.0)
    np.testing.assert_allclose(T, ref.process(f32[1], 10.1).T_odom_sensor, atol=1e-9)
    assert h.node.stats['processed'] == 2


def test_partly_nan_cloud_and_empty_frame_id_are_handled(make, rng):
    h = make(FAST + [Parameter('sensor_frame', value='base_scan')])
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    pts = room_scan(1, rng)
    pts[::3] = np.nan
    pts[1::7, 1] = np.inf
    T = h.feed_pose(cloud(pts, 1.1, frame=''))
    assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(1), 0.01, 0.1)
    h.spin_until(lambda: len(h.got['odometry']) >= 2)
    assert h.got['odometry'][-1].child_frame_id == 'base_link'
    assert ('base_link', 'base_scan') in h.node._extrinsic_missing   # the empty frame's name
    assert h.node.last_result.num_valid < 0.7 * 6000


def test_organized_big_endian_float64_cloud_is_decoded(make, rng):
    h = make(FAST)
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    pts = room_scan(1, rng)
    msg = PointCloud2(header=header(1.1), height=60, width=100, is_bigendian=True,
                      point_step=32, row_step=3208)
    msg.fields = [PointField(name=n, offset=o, datatype=8, count=1)
                  for n, o in (('x', 8), ('y', 16), ('z', 24))]
    rows = np.zeros((60, 3208), dtype=np.uint8)
    arr = np.zeros(6000, dtype=np.dtype({'names': ['x', 'y', 'z'], 'formats': ['>f8'] * 3,
                                         'offsets': [8, 16, 24], 'itemsize': 32}))
    arr['x'], arr['y'], arr['z'] = pts.T
    rows[:, :3200] = arr.view(np.uint8).reshape(60, 3200)
    msg.data = rows.tobytes()
    T = h.feed_pose(msg)
    assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(1), 0.01, 0.1)


def test_500k_point_cloud_is_aligned(make, rng):
    h = make(FAST)
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    big = transform_points(invert(sensor_pose(1)), room(rng, 500_000))
    T = h.feed_pose(cloud(big, 1.1))
    assert h.node.last_result.num_input == 500_000
    assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(1), 0.01, 0.1)


# --------------------------------------------------------------------------- real time
def test_scans_arriving_faster_than_aligned_are_skipped_newest_first(make, rng):
    h = make(FAST + [Parameter('qos.depth', value=10), Parameter('max_pending', value=1)])
    # small steps, so that any subset of scans can be aligned without a velocity estimate
    scans = [cloud(room_scan(0.3 * i, rng), 5.0 + 0.1 * i) for i in range(6)]
    # scan 0 first, aligned alone: it defines the odom frame (were it skipped, the newest
    # scan would start tracking and there would be nothing to compare with)
    h.points_pub.publish(scans[0])
    h.spin_until(lambda: h.node.stats['processed'] == 1)
    for msg in scans[1:]:        # a burst: published far faster than one scan is aligned
        h.points_pub.publish(msg)
    h.spin_until(lambda: h.node.stats['received'] == 6)
    assert h.node.wait_idle(30.0)
    h.spin_until(lambda: len(h.got['pose']) == h.node.stats['processed'])
    s = h.node.stats
    assert s['skipped'] >= 1 and s['processed'] + s['skipped'] == 6
    # the newest scan is never the one skipped
    assert messages.stamp_to_sec(h.got['pose'][-1].header.stamp) == pytest.approx(5.5)
    assert_transform_close(messages.pose_to_matrix(h.got['pose'][-1].pose),
                           invert(sensor_pose(0)) @ sensor_pose(1.5), 0.01, 0.1)


def test_a_burst_within_max_pending_is_aligned_whole_and_in_order(make, rng):
    # the default max_pending 2: one slow scan costs no scan; here 3 may wait
    h = make(FAST + [Parameter('qos.depth', value=10), Parameter('max_pending', value=3)])
    scans = [cloud(room_scan(0.3 * i, rng), 5.0 + 0.1 * i) for i in range(5)]
    h.points_pub.publish(scans[0])
    h.spin_until(lambda: h.node.stats['processed'] == 1)
    for msg in scans[1:4]:       # 3 at once: all wait, none is skipped
        h.points_pub.publish(msg)
    h.spin_until(lambda: h.node.stats['received'] == 4)
    assert h.node.wait_idle(30.0)
    h.points_pub.publish(scans[4])
    h.spin_until(lambda: h.node.stats['received'] == 5)
    assert h.node.wait_idle(30.0)
    h.spin_until(lambda: len(h.got['pose']) == 5)
    s = h.node.stats
    assert s['skipped'] == 0 and s['processed'] == 5
    stamps = [messages.stamp_to_sec(p.header.stamp) for p in h.got['pose']]
    assert stamps == pytest.approx([5.0, 5.1, 5.2, 5.3, 5.4])
    assert_transform_close(messages.pose_to_matrix(h.got['pose'][-1].pose),
                           invert(sensor_pose(0)) @ sensor_pose(1.2), 0.01, 0.1)


def test_use_sim_time_follows_clock(make, rng):
    h = make(FAST + [Parameter('use_sim_time', value=True)])
    clock_pub = h.probe.create_publisher(Clock, '/clock', 10)
    msg = Clock()
    msg.clock = messages.sec_to_stamp(4242.5)
    h.spin_until(lambda: clock_pub.get_subscription_count() > 0)
    clock_pub.publish(msg)
    h.spin_until(lambda: h.node.get_clock().now().nanoseconds == 4242_500_000_000)
    h.feed_pose(cloud(room_scan(0, rng), 4242.4))
    h.spin_until(lambda: h.got['diagnostics'])
    assert messages.stamp_to_sec(h.got['diagnostics'][-1].header.stamp) == 4242.5


def laser_scan(i, stamp):
    """Simulate a 2-D scan of a 12 x 8 m room with a box from the planar pose of sensor_pose(i)."""
    T = sensor_pose(i)
    x0, y0, yaw = T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])
    angles = -math.pi + 2 * math.pi / 720 * np.arange(720)
    d = np.stack([np.cos(angles + yaw), np.sin(angles + yaw)], axis=1)
    segs = [((-6, -4), (6, -4)), ((6, -4), (6, 4)), ((6, 4), (-6, 4)), ((-6, 4), (-6, -4)),
            ((2, 1), (3, 1)), ((3, 1), (3, 2)), ((3, 2), (2, 2)), ((2, 2), (2, 1))]
    r = np.full(720, np.inf)
    for a, b in segs:
        a, b = np.array(a, float), np.array(b, float)
        e = b - a
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide='ignore', invalid='ignore'):
            w = np.array([a[0] - x0, a[1] - y0])
            t = (w[0] * (-e[1]) - w[1] * (-e[0])) / den
            s = (d[:, 0] * w[1] - d[:, 1] * w[0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
        r = np.where(hit & (t < r), t, r)
    msg = LaserScan(header=header(stamp, 'laser'))
    msg.angle_min, msg.angle_increment = -math.pi, 2 * math.pi / 720
    msg.angle_max = msg.angle_min + 719 * msg.angle_increment
    msg.range_min, msg.range_max = 0.1, 30.0
    msg.ranges = [float(v) for v in r + np.random.default_rng(i).normal(0, 0.002, 720)]
    return msg


def test_laser_scan_input_with_the_planar_preset(make):
    h = make([Parameter('preset', value='planar_2d'), Parameter('input', value='laser_scan'),
              Parameter('local_map.voxel_size', value=0.1)])
    for i in range(5):
        T = h.feed_pose(laser_scan(i, 2.0 + 0.1 * i))
    T_gt = invert(sensor_pose(0)) @ sensor_pose(4)
    T_gt[2, 3] = 0.0
    assert_transform_close(T, T_gt, 0.02, 0.3)
    assert T[2, 3] == 0.0 and abs(T[2, 0]) < 1e-12


def test_laser_scan_input_defaults_to_the_2d_pipeline(make):
    # no preset given: input laser_scan selects planar_2d, as rangereg odometry does
    h = make([Parameter('input', value='laser_scan'), Parameter('extrinsic.timeout', value=0.0)])
    assert h.node.get_parameter('preset').value == 'planar_2d'
    assert h.node.configs.registration.dof == 'planar'
    assert h.node.configs.pipeline.motion_prior_retry == 1.5
    for i in range(4):
        T = h.feed_pose(laser_scan(i, 2.0 + 0.1 * i))
    T_gt = invert(sensor_pose(0)) @ sensor_pose(3)
    T_gt[2, 3] = 0.0
    assert_transform_close(T, T_gt, 0.02, 0.3)


def test_wheel_odometry_guess_replaces_the_motion_prior(make, rng):
    # 0.9 m jumps with no motion prior: the point-to-plane gate (1 m) nearly fails; the
    # wheel odometry increment makes the start exact
    h = make(FAST + [Parameter('initial_guess.topic', value='/wheel/odom'),
                     Parameter('motion_prior', value='none'),
                     Parameter('rejection.max_distance.max_distance', value=0.3)])
    pub = h.probe.create_publisher(Odometry, '/wheel/odom', 10)
    h.spin_until(lambda: pub.get_subscription_count() > 0)
    for i, stamp in ((0, 1.0), (6, 1.1)):
        od = Odometry(header=header(stamp, 'odom'))
        od.pose.pose = messages.matrix_to_pose(sensor_pose(i))
        pub.publish(od)
        h.spin_until(lambda: h.node._odom_buf and h.node._odom_buf[-1][0] == stamp)
        T = h.feed_pose(cloud(room_scan(i, rng), stamp))
    assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(6), 0.01, 0.1)
    guess = h.node.last_result.initial_guess
    assert_transform_close(guess, invert(sensor_pose(0)) @ sensor_pose(6), 1e-9, 1e-7)


def test_kiss_icp_crosscheck_publishes_pose_and_deviation(make, rng):
    h = make(FAST + [Parameter('crosscheck.kiss_icp', value=True),
                     Parameter('crosscheck.voxel_size', value=0.3),
                     Parameter('crosscheck.threshold', value=0.1)])
    for i in range(4):
        h.feed_pose(cloud(room_scan(i, rng), 3.0 + 0.1 * i))
    h.spin_until(lambda: len(h.got['cc_dev']) == 4 and len(h.got['cc_pose']) == 4)
    assert all(m.data < 0.05 for m in h.got['cc_dev'])
    T_kiss = messages.pose_to_matrix(h.got['cc_pose'][-1].pose)
    assert_transform_close(T_kiss, invert(sensor_pose(0)) @ sensor_pose(3), 0.05, 0.5)
    values = {kv.key for kv in h.got['diagnostics'][-1].status[0].values}
    assert 'crosscheck_deviation_m' in values


# --------------------------------------------------------------------------- frames and TF
# the LiDAR on a mast, pitched down and turned: T_base_sensor through base_link -> mast -> lidar
T_BASE_MAST = pose(0.2, 0.0, 0.6, yaw=0.4)
T_MAST_LIDAR = pose(0.1, -0.05, 0.3, pitch=0.15, yaw=0.3)
X = T_BASE_MAST @ T_MAST_LIDAR


MOUNT = tf_message([('base_link', 'mast', T_BASE_MAST), ('mast', 'lidar', T_MAST_LIDAR)])


def latest_tf(h, parent, child):
    for msg in reversed(h.got['tf']):
        for ts in msg.transforms:
            if ts.header.frame_id == parent and ts.child_frame_id == child:
                return messages.stamp_to_sec(ts.header.stamp), transform_to_matrix(ts.transform)
    return None


def base_truth(i):
    """Return odom -> base_link for room scan i (the base motion since scan 0)."""
    return X @ invert(sensor_pose(0)) @ sensor_pose(i) @ invert(X)


@pytest.mark.parametrize('when', ['before', 'after'])
def test_static_extrinsic_gives_odom_to_base_on_tf(context, make, rng, when):
    tf_node = rclpy.create_node('static_tf', context=context, start_parameter_services=False)
    tf_pub = tf_node.create_publisher(TFMessage, '/tf_static', STATIC_QOS)
    try:
        if when == 'before':            # transient-local: the node gets it on joining
            tf_pub.publish(MOUNT)
        h = make(FAST + [Parameter('extrinsic.timeout', value=10.0)])
        h.executor.add_node(tf_node)
        h.points_pub.publish(cloud(room_scan(0, rng), 20.0))
        h.spin_until(lambda: h.node.stats['received'] == 1)
        if when == 'after':             # the first scan waits for it
            time.sleep(0.2)
            assert not h.got['pose']
            tf_pub.publish(MOUNT)
        h.spin_until(lambda: h.got['pose'])
        for i in (1, 2, 3):
            h.feed_pose(cloud(room_scan(i, rng), 20.0 + 0.1 * i))
        h.spin_until(lambda: latest_tf(h, 'odom', 'base_link') is not None
                     and latest_tf(h, 'odom', 'base_link')[0] == pytest.approx(20.3))
        np.testing.assert_allclose(h.node.extrinsic, X, atol=1e-6)
        stamp, T = latest_tf(h, 'odom', 'base_link')
        assert_transform_close(T, base_truth(3), 0.01, 0.1)
        od = h.got['odometry'][-1]
        assert (od.header.frame_id, od.child_frame_id) == ('odom', 'base_link')
        np.testing.assert_allclose(messages.pose_to_matrix(od.pose.pose), T, atol=1e-6)
        np.testing.assert_allclose(messages.pose_to_matrix(h.got['pose'][-1].pose), T,
                                   atol=1e-6)
        # the node's own stamps only: TF never goes backwards
        stamps = [messages.stamp_to_sec(m.transforms[0].header.stamp) for m in h.got['tf']]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps) == 4
    finally:
        tf_node.destroy_node()


def test_missing_extrinsic_falls_back_to_identity_once_with_a_warning(make, rng):
    h = make(FAST + [Parameter('extrinsic.timeout', value=0.3)])
    t0 = time.monotonic()
    h.feed_pose(cloud(room_scan(0, rng), 1.0))
    assert time.monotonic() - t0 >= 0.3
    t0 = time.monotonic()
    T = h.feed_pose(cloud(room_scan(1, rng), 1.1))      # no second wait
    assert time.monotonic() - t0 < 0.3 + 1.0
    assert h.node._extrinsic_missing == {('base_link', 'lidar')}
    assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(1), 0.01, 0.1)


def test_bad_static_transforms_are_refused_with_the_reason(context, make, rng):
    tf_node = rclpy.create_node('static_tf', context=context, start_parameter_services=False)
    tf_pub = tf_node.create_publisher(TFMessage, '/tf_static', STATIC_QOS)
    bad = tf_message([('base_link', 'mast', T_BASE_MAST), ('mast', 'lidar', T_MAST_LIDAR),
                      ('lidar', 'base_link', np.eye(4)), ('base_link', 'cam', np.eye(4)),
                      ('base_link', 'gps', np.eye(4))])
    bad.transforms[3].transform.rotation.w = 2.0
    bad.transforms[4].transform.translation.x = float('nan')
    tf_pub.publish(bad)
    try:
        h = make(FAST + [Parameter('extrinsic.timeout', value=10.0)])
        h.executor.add_node(tf_node)
        h.feed_pose(cloud(room_scan(0, rng), 1.0))
        reasons = [r for _, _, r in h.node.extrinsics.rejected]
        assert len(reasons) == 3 and 'loop' in reasons[0] and 'not unit' in reasons[1] \
            and 'NaN' in reasons[2], reasons
        np.testing.assert_allclose(h.node.extrinsic, X, atol=1e-6)  # the good ones still count
    finally:
        tf_node.destroy_node()


@pytest.mark.parametrize('publish,invert_tf', [(True, True), (False, False)])
def test_invert_tf_and_publish_tf_false(make, rng, publish, invert_tf):
    h = make(FAST + [Parameter('publish_tf', value=publish),
                     Parameter('invert_tf', value=invert_tf)])
    for i in range(3):
        h.feed_pose(cloud(room_scan(i, rng), 1.0 + 0.1 * i))
    if not publish:
        for _ in range(20):
            h.executor.spin_once(timeout_sec=0.01)
        assert h.got['tf'] == [] and len(h.got['odometry']) == 3
        return
    h.spin_until(lambda: len(h.got['tf']) == 3)
    assert latest_tf(h, 'odom', 'base_link') is None
    _, T = latest_tf(h, 'base_link', 'odom')
    assert_transform_close(invert(T), invert(sensor_pose(0)) @ sensor_pose(2), 0.01, 0.1)


def test_twist_on_a_constant_velocity_run(context, make):
    """The base drives a constant body twist; ~/odometry's twist is it, in base_link."""
    from rangereg_ros.core.geometry import se3_exp
    xi = np.array([0.0, 0.0, 0.25, 1.2, 0.1, 0.0])          # (omega, v): yaw rate, forward
    W_b = [pose(-1.5, -0.5, -0.6, yaw=0.2) @ se3_exp(xi * 0.1 * k) for k in range(6)]
    tf_node = rclpy.create_node('static_tf', context=context, start_parameter_services=False)
    tf_pub = tf_node.create_publisher(TFMessage, '/tf_static', STATIC_QOS)
    tf_pub.publish(MOUNT)
    try:
        h = make(FAST + [Parameter('extrinsic.timeout', value=10.0),
                         Parameter('preset', value='lidar_odometry'),
                         Parameter('local_map.voxel_size', value=0.3)])
        h.executor.add_node(tf_node)
        for k, W in enumerate(W_b):
            h.feed_pose(cloud(box_scan(W @ X, seed=k), 7.0 + 0.1 * k))
        h.spin_until(lambda: len(h.got['odometry']) == 6)
        first, od = h.got['odometry'][0], h.got['odometry'][-1]
        assert np.allclose(np.diag(np.reshape(first.twist.covariance, (6, 6))), 1e6)
        tw = od.twist.twist
        # 1 mm of registration error per 0.1 s scan is 1 cm/s
        np.testing.assert_allclose([tw.linear.x, tw.linear.y, tw.linear.z], xi[3:], atol=0.03)
        np.testing.assert_allclose([tw.angular.x, tw.angular.y, tw.angular.z], xi[:3],
                                   atol=0.01)
        assert_transform_close(messages.pose_to_matrix(od.pose.pose),
                               invert(W_b[0]) @ W_b[-1], 0.005, 0.05)
        for cov in (od.pose.covariance, od.twist.covariance):
            c = np.reshape(cov, (6, 6))
            assert np.all(np.diag(c) > 0) and np.allclose(c, c.T)
            assert np.all(np.linalg.eigvalsh(c) > -1e-12)
        # twist variance = body-frame pose variance / dt^2 (dominant terms, floor aside)
        pc = np.reshape(od.pose.covariance, (6, 6))
        assert np.trace(np.reshape(od.twist.covariance, (6, 6))[:3, :3]) == pytest.approx(
            np.trace(pc[:3, :3]) / 0.01, rel=0.5)
    finally:
        tf_node.destroy_node()


def _initialpose(T, frame='map'):
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame
    messages.matrix_to_pose(T, msg.pose.pose)
    msg.pose.covariance = [0.25 if i in (0, 7) else 0.07 if i == 35 else 0.0
                           for i in range(36)]
    return msg


def test_initialpose_reseeds_localization_and_map_to_odom_composes(context, make, tmp_path):
    rng = np.random.default_rng(3)
    model = tmp_path / 'room.ply'
    write_ply(model, room(rng, 40000))                  # the prior map, in the map frame
    tf_node = rclpy.create_node('static_tf', context=context, start_parameter_services=False)
    tf_node.create_publisher(TFMessage, '/tf_static', STATIC_QOS).publish(MOUNT)
    try:
        h = make(FAST + [Parameter('reference', value='model'),
                         Parameter('model_path', value=str(model)),
                         Parameter('extrinsic.timeout', value=10.0)])
        h.executor.add_node(tf_node)
        maps = []
        late = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
        h.probe.create_subscription(PointCloud2, f'{NS}/scan_aligner/map', maps.append, late)
        h.spin_until(lambda: maps)                      # subscribed after it was published
        assert maps[0].header.frame_id == 'map' and maps[0].width == 40000
        pub = h.probe.create_publisher(PoseWithCovarianceStamped, '/initialpose', 10)
        h.spin_until(lambda: pub.get_subscription_count() > 0)

        def truth(i):                                   # the base in the map
            return sensor_pose(i) @ invert(X)

        def check(i, stamp):
            T = h.feed_pose(cloud(room_scan(i, rng), stamp))
            assert h.got['pose'][-1].header.frame_id == 'map'
            assert_transform_close(T, truth(i), 0.01, 0.1)
            h.spin_until(lambda: (latest_tf(h, 'map', 'odom') or (0,))[0] == stamp
                         and latest_tf(h, 'odom', 'base_link')[0] == stamp)
            T_map_odom, T_odom_base = latest_tf(h, 'map', 'odom')[1], \
                latest_tf(h, 'odom', 'base_link')[1]
            assert_transform_close(T_map_odom @ T_odom_base, truth(i), 0.01, 0.1)
            return T_odom_base

        # RViz's 2D Pose Estimate: 0.3 m and 5 degrees off the truth
        pub.publish(_initialpose(truth(0) @ pose(0.3, -0.2, 0.0, yaw=0.09)))
        h.spin_until(lambda: h.node._seed is not None)
        check(0, 1.0)
        check(1, 1.1)
        # bad /initialpose: logged with the reason and ignored, the pose is kept
        nan = _initialpose(truth(5))
        nan.pose.pose.position.x = float('nan')
        skew_q = _initialpose(truth(5))
        skew_q.pose.pose.orientation.w = 3.0
        for msg in (_initialpose(truth(5), frame='odom'), nan, skew_q):
            pub.publish(msg)
        h.spin_until(lambda: len(h.node.initialpose_rejected) == 3)
        r = h.node.initialpose_rejected
        assert "'odom' is not map_frame 'map'" in r[0] and 'NaN' in r[1] and 'not unit' in r[2]
        assert h.node._seed is None
        T_odom = check(2, 1.2)
        # kidnapped: the robot is elsewhere; a new /initialpose re-seeds it there
        pub.publish(_initialpose(truth(12) @ pose(0.2, 0.2, 0.0, yaw=-0.05)))
        h.spin_until(lambda: h.node._seed is not None)
        T_odom_jump = check(12, 1.3)
        # odom -> base did not jump (map -> odom took it); the twist is unknown there
        assert_transform_close(T_odom_jump, T_odom, 1e-6, 1e-4)
        assert h.got['odometry'][-1].twist.covariance[0] == pytest.approx(1e6)
        check(13, 1.4)
    finally:
        tf_node.destroy_node()


def test_initialpose_is_ignored_in_odometry(make, rng):
    h = make(FAST)
    pub = h.probe.create_publisher(PoseWithCovarianceStamped, '/initialpose', 10)
    h.spin_until(lambda: pub.get_subscription_count() > 0)
    pub.publish(_initialpose(np.eye(4)))
    h.spin_until(lambda: h.node.initialpose_rejected)
    assert 'reference is not model' in h.node.initialpose_rejected[0]


def test_local_map_is_published_only_while_subscribed(context, make, rng):
    tf_node = rclpy.create_node('static_tf', context=context, start_parameter_services=False)
    tf_node.create_publisher(TFMessage, '/tf_static', STATIC_QOS).publish(MOUNT)
    try:
        h = make(FAST + [Parameter('extrinsic.timeout', value=10.0),
                         Parameter('visualization.local_map_period', value=0.0)])
        h.executor.add_node(tf_node)
        h.feed_pose(cloud(room_scan(0, rng), 1.0))
        got = []
        sub = h.probe.create_subscription(PointCloud2, f'{NS}/scan_aligner/local_map',
                                          got.append, 5)
        h.spin_until(lambda: h.node._local_map_pub.get_subscription_count() == 1)
        h.feed_pose(cloud(room_scan(1, rng), 1.1))
        h.spin_until(lambda: got)
        assert got[-1].header.frame_id == 'odom'
        pts = messages.cloud_to_points(got[-1]).points
        # in the base odom frame: X maps the sensor's odom frame onto it
        np.testing.assert_allclose(pts, transform_points(X, h.node.pipeline.map_points()),
                                   atol=1e-4)
        h.probe.destroy_subscription(sub)
        h.spin_until(lambda: h.node._local_map_pub.get_subscription_count() == 0)
        n = len(got)
        h.feed_pose(cloud(room_scan(2, rng), 1.2))
        assert len(got) == n
    finally:
        tf_node.destroy_node()


def test_frame_parameters_are_checked(context, make):
    with pytest.raises(ConfigError, match='base_frame and odom_frame'):
        ScanAligner(context=context, namespace=NS,
                    parameter_overrides=[Parameter('base_frame', value='odom')])
    h = make(FAST)
    res = h.node.set_parameters([Parameter('odom_frame', value='base_link')])[0]
    assert not res.successful and 'base_frame and odom_frame' in res.reason


# --------------------------------------------------------------------------- RViz
RVIZ_TYPES = {'rviz_default_plugins/PointCloud2': 'sensor_msgs/msg/PointCloud2',
              'rviz_default_plugins/Path': 'nav_msgs/msg/Path',
              'rviz_default_plugins/MarkerArray': 'visualization_msgs/msg/MarkerArray',
              'rviz_default_plugins/SetInitialPose':
                  'geometry_msgs/msg/PoseWithCovarianceStamped'}


def _rviz_topics(tree, out):
    if isinstance(tree, dict):
        if isinstance(tree.get('Topic'), dict):
            out.append((tree['Class'], tree['Topic']))
        for v in tree.values():
            _rviz_topics(v, out)
    elif isinstance(tree, list):
        for v in tree:
            _rviz_topics(v, out)
    return out


def test_every_topic_of_the_shipped_rviz_config_is_the_nodes(context):
    cfg = yaml.safe_load((CONFIG_DIR / 'scan_aligner.rviz').read_text())
    assert cfg['Visualization Manager']['Global Options']['Fixed Frame'] == 'odom'
    topics = _rviz_topics(cfg, [])
    names = {t['Value'] for _, t in topics}
    assert {'/points', '/scan_aligner/path', '/scan_aligner/local_map',
            '/scan_aligner/residuals', '/scan_aligner/motion_markers'} <= names
    node = ScanAligner(context=context, namespace='/', parameter_overrides=FAST)
    try:
        pubs = dict(node.get_publisher_names_and_types_by_node('scan_aligner', '/'))
        subs = dict(node.get_subscriber_names_and_types_by_node('scan_aligner', '/'))
        for cls, topic in topics:
            name, want = topic['Value'], RVIZ_TYPES[cls]
            theirs = subs if name in ('/points', '/initialpose') else pubs
            assert want in theirs.get(name, []), f'{cls} on {name}: the node has {theirs}'
            if name == '/points':      # sensor-data QoS, as the node subscribes
                assert topic['Reliability Policy'] == 'Best Effort'
            if name == '/scan_aligner/map':
                assert topic['Durability Policy'] == 'Transient Local'
    finally:
        node.destroy_node()


def test_the_tf2_buffer_is_used_where_tf2_ros_imports(context, monkeypatch):
    """tf2_ros is not installable here: a stand-in with its API checks the adapter."""
    import sys
    import types
    from rangereg_ros.ros.tf_io import make_extrinsics

    class TransformException(Exception):
        pass

    class Buffer:
        def lookup_transform(self, target, source, when):
            if (target, source) != ('base_link', 'lidar'):
                raise TransformException(f'"{target}" and "{source}" are not connected')
            ts = TransformStamped()
            fill_transform(X, ts.transform)
            return ts

    listeners = []

    def listener(buffer, node, static_only=False):
        listeners.append(static_only)

    fake = types.SimpleNamespace(Buffer=Buffer, TransformListener=listener,
                                 TransformException=TransformException)
    monkeypatch.setitem(sys.modules, 'tf2_ros', fake)
    node = rclpy.create_node('tf2_adapter', context=context, start_parameter_services=False)
    try:
        ex = make_extrinsics(node)
        assert ex.backend == 'tf2_ros.Buffer' and listeners == [True]
        np.testing.assert_allclose(ex.lookup('base_link', '/lidar'), X, atol=1e-9)
        assert ex.lookup('base_link', 'cam') is None
        assert 'not connected' in ex.explain('base_link', 'cam')
        assert ex.wait('base_link', 'cam', time.monotonic() + 0.1) is None
    finally:
        node.destroy_node()
