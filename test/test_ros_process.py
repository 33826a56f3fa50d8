"""The installed scan_aligner executable, resolved like ``ros2 run``, fed across processes."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from ament_index_python.packages import get_package_prefix
from conftest import assert_transform_close, DATA_DIR, REPO
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from rangereg_ros import messages
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

OUTDOOR = DATA_DIR / 'koide3_gicp_outdoor_pair'


@pytest.fixture(scope='module')
def installed(tmp_path_factory):
    """colcon-build the package into a temporary workspace; yields (env, executable)."""
    ws = tmp_path_factory.mktemp('ws')
    colcon = Path(sys.executable).with_name('colcon')
    proc = subprocess.run(
        [str(colcon), '--log-base', str(ws / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install')],
        cwd=ws, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix_dir = ws / 'install' / 'rangereg_ros'
    site = next(prefix_dir.glob('lib/python3*/site-packages'))
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = str(prefix_dir) + os.pathsep + env.get('AMENT_PREFIX_PATH', '')
    env['PYTHONPATH'] = str(site)
    env['PYTHONUNBUFFERED'] = '1'
    # resolve the executable exactly as `ros2 run rangereg_ros scan_aligner` does
    old = os.environ.get('AMENT_PREFIX_PATH')
    os.environ['AMENT_PREFIX_PATH'] = env['AMENT_PREFIX_PATH']
    try:
        prefix = get_package_prefix('rangereg_ros')
    finally:
        if old is None:
            del os.environ['AMENT_PREFIX_PATH']
        else:
            os.environ['AMENT_PREFIX_PATH'] = old
    exe = Path(prefix) / 'lib' / 'rangereg_ros' / 'scan_aligner'
    assert exe.is_file() and os.access(exe, os.X_OK)
    share = Path(prefix) / 'share' / 'rangereg_ros' / 'config'
    assert (share / 'node_default.yaml').is_file() and (share / 'fastdds_large_clouds.xml') \
        .is_file()
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(share / 'fastdds_large_clouds.xml')
    yield env, exe, share


def read_pcd(path):
    raw = path.read_bytes()
    start = raw.index(b'DATA binary\n') + len(b'DATA binary\n')
    n = int(next(ln for ln in raw[:start].decode().splitlines()
                 if ln.startswith('POINTS')).split()[1])
    arr = np.frombuffer(raw[start:], dtype='<f4', count=4 * n).reshape(n, 4)
    return arr[:, :3].astype(np.float64)


def test_executable_tracks_the_outdoor_pair_across_processes(installed, tmp_path):
    env, exe, share = installed
    log = (tmp_path / 'node.log').open('w+')
    proc = subprocess.Popen(
        [str(exe), '--ros-args', '--params-file', str(share / 'node_default.yaml'),
         '-p', 'diagnostics.period:=0.0', '-p', 'max_range:=80', '-r', '__node:=aligner_proc',
         '-r', '__ns:=/proc_test'], env=env, stdout=log, stderr=subprocess.STDOUT)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('feeder', context=ctx, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    poses = []
    node.create_subscription(PoseStamped, '/proc_test/aligner_proc/pose', poses.append, 10)
    pub = node.create_publisher(PointCloud2, '/proc_test/points', 10)
    T_gt = np.loadtxt(OUTDOOR / 'T_target_source.txt')
    try:
        def spin_until(pred, timeout):
            deadline = time.monotonic() + timeout
            while not pred() and time.monotonic() < deadline and proc.poll() is None:
                executor.spin_once(timeout_sec=0.05)
            return pred()

        assert spin_until(lambda: pub.get_subscription_count() > 0
                          and node.count_publishers('/proc_test/aligner_proc/pose') > 0, 30.0)
        for i, name in enumerate(('251370668.pcd', '251371071.pcd')):
            h = Header(frame_id='velodyne')
            h.stamp = messages.sec_to_stamp(50.0 + 0.1 * i)
            msg = messages.points_to_cloud(read_pcd(OUTDOOR / name), h)
            for _ in range(5):   # best effort: the first may race discovery; resend (same stamp)
                pub.publish(msg)
                if spin_until(lambda: len(poses) > i, 3.0):
                    break
            assert len(poses) == i + 1, f'no pose for scan {i}'
        assert messages.stamp_to_sec(poses[1].header.stamp) == pytest.approx(50.1)
        assert poses[1].header.frame_id == 'odom'
        assert_transform_close(messages.pose_to_matrix(poses[1].pose), T_gt, 0.05, 1.0)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
        log.seek(0)
        output = log.read()
        log.close()
    assert rc == 0, output
    assert 'aligning points to local_map' in output


@pytest.mark.parametrize('args,message', [
    (['-p', 'reference:=model'], 'model_path is empty'),
    (['-p', 'reference:=model', '-p', 'model_path:=/no/such/map.ply'], '/no/such/map.ply'),
    (['-p', 'metric:=point_to_blob'], "unknown metric method 'point_to_blob'"),
])
def test_start_up_errors_exit_2_with_one_line(installed, args, message):
    env, exe, share = installed
    proc = subprocess.run([str(exe), '--ros-args', '--params-file',
                           str(share / 'node_default.yaml'), *args], env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith('scan_aligner: error:') \
        and message in lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr
