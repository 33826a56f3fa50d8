"""Bags in sqlite3, mcap and ROS 1 form: scans decode the same; bad bags give clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.bag import (BagError, cloud_message, iter_raw, laserscan_message,
                              pose_message, read_poses, read_scans, typestore, write_bag)
from rangereg_ros.messages import cloud_to_points
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2


def _cloud(rng, n=200):
    pts = rng.uniform(-10, 10, size=(n, 3)).astype(np.float32)
    return pts, (rng.uniform(-0.05, 0.05, n)).astype(np.float32)


def _records(ts, rng, with_bad=False):
    out, truth = [], []
    for k in range(3):
        pts, t = _cloud(rng)
        stamp = 10.0 + 0.1 * k
        cols = {'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2],
                'intensity': np.full(len(pts), 7.0, np.float32),
                'ring': np.arange(len(pts)).astype(np.uint16) % 16, 'time': t}
        msg = cloud_message(ts, stamp, 'lidar', cols)
        if with_bad and k == 1:
            msg.data = msg.data[:100]          # shorter than width * point_step
        out.append(('/points', 'sensor_msgs/msg/PointCloud2', int(stamp * 1e9), msg))
        T = np.eye(4)
        T[0, 3] = k
        out.append(('/gt', 'geometry_msgs/msg/PoseStamped', int(stamp * 1e9),
                    pose_message(ts, stamp, 'world', T)))
        truth.append((stamp, pts, t))
    ranges = np.array([1.0, 2.0, np.inf, 4.0])
    out.append(('/scan', 'sensor_msgs/msg/LaserScan', int(10.5e9),
                laserscan_message(ts, 10.5, 'laser', 0.0, np.pi / 2, ranges, 0.1, 30.0)))
    return out, truth


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap', 'ros1'])
def test_storages_read_the_same(tmp_path, rng, storage):
    ts = typestore('ros1' if storage == 'ros1' else 'ros2')
    path = tmp_path / ('b.bag' if storage == 'ros1' else 'b')
    recs, truth = _records(ts, rng)
    assert write_bag(path, recs, storage=storage, typestore=ts) == len(recs)
    scans = list(read_scans(path, '/points'))
    assert len(scans) == 3
    for s, (stamp, pts, t) in zip(scans, truth):
        assert s.stamp_s == pytest.approx(stamp, abs=1e-9) and s.frame_id == 'lidar'
        assert np.array_equal(s.points, pts.astype(np.float64))
        assert np.allclose(s.times, t)
    (laser,) = list(read_scans(path, '/scan'))
    assert np.allclose(laser.points, [[1, 0, 0], [0, 2, 0], [0, -4, 0]], atol=1e-6)
    stamps, poses = read_poses(path, '/gt')
    assert np.allclose(poses[:, 0, 3], [0, 1, 2]) and np.allclose(stamps, [10.0, 10.1, 10.2])


def test_ros1_raw_messages_become_ros2_cdr(tmp_path, rng):
    ts = typestore('ros1')
    recs, truth = _records(ts, rng)
    write_bag(tmp_path / 'b.bag', recs, storage='ros1', typestore=ts)
    raws = [r for r in iter_raw(tmp_path / 'b.bag', ['/points'])]
    msg = deserialize_message(raws[0][3], PointCloud2)
    assert msg.width == 200 and msg.header.frame_id == 'lidar'
    assert np.array_equal(cloud_to_points(msg).points, truth[0][1].astype(np.float64))


def test_one_bad_message_is_skipped(tmp_path, rng):
    ts = typestore('ros2')
    recs, _ = _records(ts, rng, with_bad=True)
    write_bag(tmp_path / 'b', recs, typestore=ts)
    skipped = []
    scans = list(read_scans(tmp_path / 'b', '/points', on_skip=lambda i, r: skipped.append(r)))
    assert [s.index for s in scans] == [0, 2]
    assert len(skipped) == 1 and 'message 1' in skipped[0]


def test_bad_bags(tmp_path, rng):
    with pytest.raises(FileNotFoundError):
        list(read_scans(tmp_path / 'missing'))
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match='no metadata.yaml'):
        list(read_scans(tmp_path / 'empty'))
    ts = typestore('ros2')
    recs, _ = _records(ts, rng)
    write_bag(tmp_path / 'b', recs, typestore=ts)
    with pytest.raises(BagError, match=r'no topic /nope in the bag; it has /gt'):
        list(read_scans(tmp_path / 'b', '/nope'))
    with pytest.raises(BagError, match='has type geometry_msgs/msg/PoseStamped, which is not '
                       'supported'):
        list(read_scans(tmp_path / 'b', '/gt'))
    with pytest.raises(BagError, match='several scan topics'):
        list(read_scans(tmp_path / 'b'))
    (tmp_path / 'x.bag').write_bytes(b'not a bag at all')
    with pytest.raises(BagError, match='cannot open bag'):
        list(read_scans(tmp_path / 'x.bag'))


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap', 'ros1'])
def test_truncated_bag(tmp_path, rng, storage):
    ts = typestore('ros1' if storage == 'ros1' else 'ros2')
    path = tmp_path / ('b.bag' if storage == 'ros1' else 'b')
    recs, _ = _records(ts, rng)
    write_bag(path, recs, storage=storage, typestore=ts)
    f = path if storage == 'ros1' else next(p for p in path.iterdir()
                                            if p.suffix in ('.db3', '.mcap'))
    data = f.read_bytes()
    f.write_bytes(data[:len(data) // 2])
    with pytest.raises(BagError, match='truncated or corrupt|cannot open bag'):
        list(read_scans(path, '/points'))
