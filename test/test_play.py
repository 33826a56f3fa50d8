"""A bag played into the scan_aligner process across DDS gives the offline pipeline's poses."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
from rangereg_ros.bag import read_scans
from rangereg_ros.cli.simulate import write_sequence
from rangereg_ros.ros.demo import hermetic_env, play_into_node
from rangereg_ros.odometry import NODE_DEFAULT_PRESET
from rangereg_ros.odometry.node_config import node_configs
from rangereg_ros.odometry.offline import InputScan, run_pipeline
from rangereg_ros.sim.simulate import make_sequence
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan


def test_play_into_node_matches_offline(tmp_path):
    seq = make_sequence('indoor', 'vlp16', frames=6, seed=2)
    bag = tmp_path / 'bag'
    write_sequence(bag, seq, storage='sqlite3')
    params = ['qos.reliability:=reliable', 'qos.depth:=10', 'max_range:=30.0']
    stamps, poses, log = play_into_node(bag, params, tmp_path, rate=0.1, expected=6,
                                        env=hermetic_env())
    assert len(poses) == 6, (stamps, log[-2000:])
    configs = node_configs(NODE_DEFAULT_PRESET, {'max_range': 30.0})   # the node's default
    offline = run_pipeline((InputScan(s.index, s.stamp_s, s.points, s.times, str(s.index))
                            for s in read_scans(bag, '/points')), configs)
    assert np.allclose(stamps, offline.stamps, atol=1e-9)
    assert np.allclose(poses, np.array(offline.poses), atol=1e-6)
    _, gt = seq.ground_truth()
    assert np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.05


def test_play_cli_errors_are_one_line(tmp_path):
    cmd = [sys.executable, '-m', 'rangereg_ros.cli.main', 'play']
    r = subprocess.run(cmd + [str(tmp_path / 'missing')], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and 'Traceback' not in r.stderr and 'missing' in r.stderr
    seq = make_sequence('indoor', 'laser2d', frames=2)
    write_sequence(tmp_path / 'b', seq)
    r = subprocess.run(cmd + [str(tmp_path / 'b'), '--topics', '/nope'], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and 'no topic /nope' in r.stderr, r.stderr
    r = subprocess.run(cmd + [str(tmp_path / 'b'), '--remap', 'bad'], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and 'FROM:=TO' in r.stderr


def test_play_cli_publishes_with_clock(tmp_path):
    seq = make_sequence('indoor', 'laser2d', frames=5)
    write_sequence(tmp_path / 'b', seq, storage='mcap')
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('probe_play', context=ctx)
    got, clocks = [], []
    node.create_subscription(LaserScan, '/laser', got.append, 10)
    node.create_subscription(Clock, '/clock', clocks.append, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = []
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.05) for _ in iter(
        lambda: bool(stop), True)], daemon=True)
    th.start()
    try:
        r = subprocess.run([sys.executable, '-m', 'rangereg_ros.cli.main', 'play',
                            str(tmp_path / 'b'), '--topics', '/scan', '--remap',
                            '/scan:=/laser', '--clock', '--rate', '2', '--quiet',
                            '--require-subscribers', '--wait-for-subscribers', '20'],
                           capture_output=True, text=True, timeout=90, env=hermetic_env())
        assert r.returncode == 0, r.stderr
        assert 'played 5 messages' in r.stdout
        deadline = time.monotonic() + 5
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.append(1)
        th.join(timeout=2)
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert len(got) == 5 and got[0].header.frame_id == 'laser'
    assert np.allclose(np.asarray(got[0].ranges)[:10], seq.simulator.scan(0).ranges[:10],
                       atol=1e-4)
    assert clocks and clocks[-1].clock.sec >= 1_000_000_000
