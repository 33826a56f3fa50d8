"""PointCloud2 / LaserScan / Pose conversions, for rclpy messages and rosbags dataclasses."""

from __future__ import annotations

import math

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose
import numpy as np
import pytest
from rangereg_ros import messages
from rosbags.typesys import get_typestore, Stores
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import LaserScan, PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

TS = get_typestore(Stores.ROS2_JAZZY)
CODES = {'i1': 1, 'u1': 2, 'i2': 3, 'u2': 4, 'i4': 5, 'u4': 6, 'f4': 7, 'f8': 8}


def build_cloud(columns, fmt, offsets=None, point_step=None, width=None, height=1,
                row_pad=0, bigendian=False, counts=None, flavour='rclpy', stamp=(12, 5)):
    """
    Build a PointCloud2 by hand, the way drivers lay them out.

    ``columns`` maps field name -> (N,) or (N, count) values, ``fmt`` name -> numpy code.
    """
    names = list(columns)
    counts = counts or {}
    n = len(np.asarray(columns[names[0]]))
    width = n if width is None else width
    assert width * height == n
    order = '>' if bigendian else '<'
    if offsets is None:
        offsets, off = {}, 0
        for nm in names:
            offsets[nm] = off
            off += np.dtype(fmt[nm]).itemsize * counts.get(nm, 1)
        point_step = point_step or off
    formats = [(order + fmt[nm], (counts[nm],)) if counts.get(nm, 1) > 1 else order + fmt[nm]
               for nm in names]
    dt = np.dtype({'names': names, 'formats': formats,
                   'offsets': [offsets[nm] for nm in names], 'itemsize': point_step})
    arr = np.zeros(n, dtype=dt)
    for nm in names:
        arr[nm] = columns[nm]
    rows = arr.view(np.uint8).reshape(height, width * point_step)
    rows = np.concatenate([rows, np.full((height, row_pad), 0xAB, dtype=np.uint8)], axis=1)
    data = rows.tobytes()
    row_step = width * point_step + row_pad
    if flavour == 'rosbags':
        PF = TS.types['sensor_msgs/msg/PointField']
        fields = [PF(name=nm, offset=offsets[nm], datatype=CODES[fmt[nm]],
                     count=counts.get(nm, 1)) for nm in names]
        header = TS.types['std_msgs/msg/Header'](
            stamp=TS.types['builtin_interfaces/msg/Time'](sec=stamp[0], nanosec=stamp[1]),
            frame_id='lidar')
        return TS.types['sensor_msgs/msg/PointCloud2'](
            header=header, height=height, width=width, fields=fields, is_bigendian=bigendian,
            point_step=point_step, row_step=row_step,
            data=np.frombuffer(data, dtype=np.uint8), is_dense=False)
    msg = PointCloud2()
    msg.header = Header(stamp=Time(sec=stamp[0], nanosec=stamp[1]), frame_id='lidar')
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=nm, offset=offsets[nm], datatype=CODES[fmt[nm]],
                             count=counts.get(nm, 1)) for nm in names]
    msg.is_bigendian = bigendian
    msg.point_step, msg.row_step = point_step, row_step
    msg.data = data
    return msg


@pytest.fixture
def xyz(rng):
    return rng.uniform(-20, 20, (64, 3))


@pytest.mark.parametrize('flavour', ['rclpy', 'rosbags'])
def test_padded_reordered_fields_with_intensity(xyz, flavour):
    # intensity first, x/y/z after it, 4 bytes padding per point and between rows
    cols = {'intensity': np.arange(64.0), 'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2]}
    fmt = {'intensity': 'f4', 'x': 'f4', 'y': 'f4', 'z': 'f4'}
    msg = build_cloud(cols, fmt, offsets={'intensity': 0, 'x': 8, 'y': 12, 'z': 16},
                      point_step=24, width=16, height=4, row_pad=12, flavour=flavour)
    out = messages.cloud_to_points(msg)
    np.testing.assert_array_equal(out.points, xyz.astype(np.float32).astype(np.float64))
    assert out.frame_id == 'lidar' and out.stamp_s == pytest.approx(12 + 5e-9)
    assert out.times is None and out.num_raw == 64
    inten = messages.cloud_fields(msg, ['intensity'])['intensity']
    np.testing.assert_array_equal(inten, np.arange(64.0))


@pytest.mark.parametrize('flavour', ['rclpy', 'rosbags'])
@pytest.mark.parametrize('code', ['f8', 'i2', 'i4', 'u2', 'f4'])
def test_big_endian_and_every_coordinate_type(rng, code, flavour):
    vals = rng.integers(0, 200, (30, 3)).astype(np.float64)
    cols = {'x': vals[:, 0], 'y': vals[:, 1], 'z': vals[:, 2]}
    msg = build_cloud(cols, {'x': code, 'y': code, 'z': code}, bigendian=True,
                      flavour=flavour)
    np.testing.assert_array_equal(messages.cloud_to_points(msg).points, vals)


def test_organized_cloud_with_nans_keeps_row_major_order(xyz):
    pts = xyz.copy()
    pts[[3, 17, 40]] = np.nan
    pts[50, 2] = np.inf
    cols = {'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2]}
    msg = build_cloud(cols, {'x': 'f8', 'y': 'f8', 'z': 'f8'}, width=8, height=8, row_pad=5)
    out = messages.cloud_to_points(msg)
    keep = np.isfinite(pts).all(axis=1)
    assert out.points.shape == (60, 3) and out.num_raw == 64
    np.testing.assert_array_equal(out.points, pts[keep])


def test_field_with_count_greater_than_one(xyz):
    # x is a 3-vector field (count 3); y and z follow it
    cols = {'x': np.column_stack([xyz[:, 0], np.ones(64), np.ones(64)]), 'y': xyz[:, 1],
            'z': xyz[:, 2]}
    msg = build_cloud(cols, {'x': 'f4', 'y': 'f4', 'z': 'f4'}, counts={'x': 3})
    np.testing.assert_allclose(messages.cloud_to_points(msg).points, xyz, atol=1e-5)


@pytest.mark.parametrize('name,code,values,expect', [
    ('t', 'u4', np.arange(64) * 1_000_000, np.arange(64) * 1e-3),            # Ouster ns
    ('time', 'f4', np.linspace(-0.05, 0.05, 64), np.linspace(-0.05, 0.05, 64)),  # Velodyne s
    ('timestamp', 'f8', 12.0 + np.linspace(0, 0.1, 64), np.linspace(0, 0.1, 64)),  # absolute
])
def test_per_point_time_fields_become_seconds_after_the_stamp(xyz, name, code, values,
                                                              expect):
    cols = {'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2], name: values}
    msg = build_cloud(cols, {'x': 'f4', 'y': 'f4', 'z': 'f4', name: code}, stamp=(12, 0))
    out = messages.cloud_to_points(msg)
    assert out.time_field == name
    np.testing.assert_allclose(out.times, expect, atol=1e-6)
    assert messages.cloud_to_points(msg, with_times=False).times is None


def test_nan_rows_drop_their_times_too(xyz):
    pts = xyz.copy()
    pts[5] = np.nan
    cols = {'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2], 't': np.arange(64)}
    out = messages.cloud_to_points(build_cloud(cols, {'x': 'f4', 'y': 'f4', 'z': 'f4',
                                                      't': 'u4'}))
    assert out.times.shape == (63,) and 5e-9 not in out.times


def test_make_cloud_round_trip_and_dense_flag(rng):
    pts = rng.normal(size=(100, 3))
    res = rng.uniform(0, 1, 100)
    msg = messages.points_to_cloud(pts, Header(frame_id='odom'), residual=res,
                                   weight=np.ones(100))
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'residual', 'weight']
    assert msg.point_step == 20 and msg.row_step == 2000 and msg.is_dense
    cols = messages.cloud_fields(msg, ['x', 'y', 'z', 'residual', 'weight'])
    np.testing.assert_allclose(cols['residual'], res, rtol=1e-6)
    np.testing.assert_allclose(messages.cloud_to_points(msg).points, pts, rtol=1e-6)
    empty = messages.points_to_cloud(np.zeros((0, 3)))
    assert empty.width == 0 and messages.cloud_to_points(empty).points.shape == (0, 3)


@pytest.mark.parametrize('flavour', ['rclpy', 'rosbags'])
def test_one_builder_keeps_column_dtypes_for_rclpy_and_rosbags_classes(rng, flavour):
    n = 50
    cols = {'x': rng.normal(size=n).astype(np.float32), 'y': rng.normal(size=n).astype('>f4'),
            'z': rng.normal(size=n).astype(np.float32),
            'intensity': rng.uniform(0, 255, n).astype(np.float32),
            'ring': (np.arange(n) % 16).astype(np.uint16),
            'time': rng.uniform(-0.05, 0.05, n).astype(np.float64)}
    if flavour == 'rosbags':
        header = messages.make_header(3.25, 'lidar', TS.types['std_msgs/msg/Header'],
                                      TS.types['builtin_interfaces/msg/Time'])
        msg = messages.make_cloud(cols, header, TS.types['sensor_msgs/msg/PointCloud2'],
                                  TS.types['sensor_msgs/msg/PointField'])
        TS.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2')   # a valid rosbags message
    else:
        msg = messages.make_cloud(cols, messages.make_header(3.25, 'lidar'))
    assert [f.name for f in msg.fields] == list(cols)
    assert [int(f.datatype) for f in msg.fields] == [7, 7, 7, 7, 4, 8]
    assert [int(f.offset) for f in msg.fields] == [0, 4, 8, 12, 16, 18]
    assert msg.point_step == 26 and msg.row_step == 26 * n and not msg.is_bigendian
    out = messages.cloud_to_points(msg)
    assert out.frame_id == 'lidar' and out.stamp_s == 3.25 and out.time_field == 'time'
    np.testing.assert_array_equal(out.points[:, 1], cols['y'].astype(np.float64))
    np.testing.assert_array_equal(out.times, cols['time'])
    dec = messages.cloud_fields(msg, ['ring', 'intensity'])
    assert dec['ring'].dtype == np.uint16 and np.array_equal(dec['ring'], cols['ring'])
    assert messages.POINTFIELD_DTYPES[messages.DTYPE_POINTFIELDS['u2']] == 'u2'


def test_builder_rejects_unsupported_dtypes_and_ragged_columns():
    with pytest.raises(ValueError, match="field 'n' has dtype int64"):
        messages.make_cloud({'x': np.zeros(3, np.float32), 'n': np.zeros(3, np.int64)})
    with pytest.raises(ValueError, match="field 'y' has 2 values, expected 3"):
        messages.make_cloud({'x': np.zeros(3), 'y': np.zeros(2)})
    msg = messages.make_cloud({'x': [1.0, 2.0], 'y': [0.0, 0.0], 'z': [0.0, 0.0]},
                              dtype=np.float32)
    assert msg.point_step == 12 and list(messages.cloud_to_points(msg).points[:, 0]) == [1, 2]


def test_motion_markers_clear_then_arrows(rng):
    pts = rng.normal(size=(100, 3))
    disp = np.zeros((100, 3))
    disp[:, 2] = np.linspace(0, 0.5, 100)
    stamp = messages.sec_to_stamp(7.0)
    arr = messages.motion_markers(pts, disp, stamp, 'odom', max_markers=10)
    assert arr.markers[0].action == Marker.DELETEALL and len(arr.markers) == 11
    last = arr.markers[-1]
    assert last.type == Marker.ARROW and last.header.frame_id == 'odom' and last.ns == 'motion'
    assert [m.id for m in arr.markers[1:]] == list(range(10))
    np.testing.assert_allclose([last.points[0].x, last.points[0].y, last.points[0].z], pts[90])
    assert last.points[1].z == pytest.approx(pts[90, 2] + disp[90, 2])
    assert last.color.r == pytest.approx(disp[90, 2] / 0.5) and arr.markers[1].color.b == 1.0


def _good(xyz):
    return build_cloud({'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2]},
                       {'x': 'f4', 'y': 'f4', 'z': 'f4'})


@pytest.mark.parametrize('mutate,match', [
    (lambda m: setattr(m, 'fields', [f for f in m.fields if f.name != 'z']), 'no field.*z'),
    (lambda m: setattr(m, 'point_step', 8), "field 'z'.*does not fit in point_step 8"),
    (lambda m: setattr(m, 'point_step', 0), 'point_step is 0'),
    (lambda m: setattr(m, 'data', bytes(m.data)[:100]), 'data has 100 bytes'),
    (lambda m: (setattr(m, 'width', 2 ** 31), setattr(m, 'height', 2 ** 31)), 'overflows'),
    (lambda m: (setattr(m, 'width', 65536), setattr(m, 'height', 65536)), 'overflows'),
    (lambda m: (setattr(m, 'width', 8), setattr(m, 'height', 8), setattr(m, 'row_step', 4)),
     'row_step 4 is smaller'),
    (lambda m: setattr(m.fields[0], 'datatype', 42), "field 'x' has unknown datatype 42"),
    (lambda m: m.fields.append(PointField(name='x', offset=0, datatype=7, count=1)),
     "'x' appears twice"),
])
def test_malformed_clouds_raise_value_errors_naming_the_problem(xyz, mutate, match):
    msg = _good(xyz)
    mutate(msg)
    with pytest.raises(ValueError, match=match):
        messages.cloud_to_points(msg)


def test_unknown_datatype_in_an_unused_field_is_ignored(xyz):
    msg = _good(xyz)
    msg.fields.append(PointField(name='ring', offset=0, datatype=99, count=1))
    assert messages.cloud_to_points(msg).points.shape == (64, 3)


def test_laser_scan_to_points_filters_invalid_beams():
    msg = LaserScan()
    msg.header.frame_id = 'laser'
    msg.angle_min, msg.angle_increment = -math.pi / 2, math.pi / 4
    msg.range_min, msg.range_max = 0.1, 10.0
    msg.time_increment = 0.001
    msg.ranges = [1.0, float('inf'), 2.0, float('nan'), 20.0, 0.05, 3.0]
    out = messages.scan_to_points(msg)
    angles = -math.pi / 2 + math.pi / 4 * np.array([0, 2, 6])
    r = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(out.points, np.column_stack([r * np.cos(angles),
                                                            r * np.sin(angles), np.zeros(3)]),
                               atol=1e-7)
    np.testing.assert_allclose(out.times, [0.0, 0.002, 0.006])
    msg.angle_increment = 0.0
    with pytest.raises(ValueError, match='angle_increment is 0'):
        messages.scan_to_points(msg)


def test_pose_round_trip_and_bad_quaternion(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    pose = messages.matrix_to_pose(T)
    assert isinstance(pose, Pose)
    np.testing.assert_allclose(messages.pose_to_matrix(pose), T, atol=1e-12)
    pose.orientation.w = pose.orientation.x = pose.orientation.y = pose.orientation.z = 0.0
    with pytest.raises(ValueError, match='not a valid quaternion'):
        messages.pose_to_matrix(pose)


def test_covariance_is_reordered_translation_first():
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])   # core: rx ry rz tx ty tz
    cov[0, 3] = cov[3, 0] = 0.5
    ros = np.array(messages.covariance_to_ros(cov)).reshape(6, 6)
    np.testing.assert_array_equal(np.diag(ros), [4.0, 5.0, 6.0, 1.0, 2.0, 3.0])
    assert ros[0, 3] == 0.5 and ros[3, 0] == 0.5
    assert messages.covariance_to_ros(None) == [0.0] * 36


def test_stamps_round_trip():
    stamp = messages.sec_to_stamp(1700000000.123456789)
    assert stamp.sec == 1700000000 and abs(stamp.nanosec - 123456789) <= 256
    assert messages.stamp_to_ns(Time(sec=3, nanosec=7)) == 3_000_000_007
