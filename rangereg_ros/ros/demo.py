"""
``make demo``: simulate, play into the node across DDS, evaluate against ground truth.

1. simulate a short LiDAR sequence (street, VLP-16) into a rosbag2;
2. start the ``scan_aligner`` executable as a separate process, resolved like ``ros2 run``
   (``get_package_prefix('rangereg_ros') + '/lib/rangereg_ros/scan_aligner'``);
3. play the bag into it across DDS and record its ``~/pose``;
4. run kiss-icp (and our pipeline offline) on the same scans;
5. print a table of ATE and drift against the ground truth and write a PNG plot.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import List, Optional

from ament_index_python.packages import get_package_prefix, PackageNotFoundError
from geometry_msgs.msg import PoseStamped
import numpy as np
from rangereg_ros.bag import bag_topics, read_scans
from rangereg_ros.cli.evaluate import plot
from rangereg_ros.cli.simulate import write_sequence
from rangereg_ros.core.config import config_dirs
from rangereg_ros.core.kernels import warm_up
from rangereg_ros.eval.trajectory import evaluate, Trajectory, write_tum
from rangereg_ros.messages import pose_to_matrix, stamp_to_sec
from rangereg_ros.odometry.node_config import node_configs
from rangereg_ros.odometry.offline import InputScan, run_pipeline
from rangereg_ros.ros.player import BagPlayer
from rangereg_ros.sim.simulate import make_sequence
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy


def scan_aligner_executable() -> str:
    try:
        prefix = get_package_prefix('rangereg_ros')
    except PackageNotFoundError:
        raise SystemExit('demo: rangereg_ros is not in the ament index; build it and source '
                         'install/setup.bash (make demo does both)') from None
    exe = Path(prefix) / 'lib' / 'rangereg_ros' / 'scan_aligner'
    if not exe.is_file():
        raise SystemExit(f'demo: {exe} not found; build the package with colcon')
    return str(exe)


def hermetic_env() -> dict:
    """DDS settings for a local run: loopback discovery, large-cloud profile, own domain."""
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
    if 'FASTRTPS_DEFAULT_PROFILES_FILE' not in env:
        for d in config_dirs():
            if (d / 'fastdds_large_clouds.xml').is_file():
                env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(d / 'fastdds_large_clouds.xml')
                break
    return env


class PoseRecorder:
    """Subscribe to a PoseStamped topic in a background executor and keep every pose."""

    def __init__(self, topic: str, context=None) -> None:
        self.node = rclpy.create_node('rangereg_demo_recorder', context=context,
                                      start_parameter_services=False)
        self.stamps: List[float] = []
        self.poses: List[np.ndarray] = []
        self.arrival: List[float] = []
        self._lock = threading.Lock()
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.sub = self.node.create_subscription(PoseStamped, topic, self._on_pose, qos)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._stop = False
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.05)

    def _on_pose(self, msg) -> None:
        with self._lock:
            self.stamps.append(stamp_to_sec(msg.header.stamp))
            self.poses.append(pose_to_matrix(msg.pose))
            self.arrival.append(time.monotonic())

    def count(self) -> int:
        with self._lock:
            return len(self.poses)

    def wait_for(self, n: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.count() >= n:
                return True
            time.sleep(0.02)
        return self.count() >= n

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)
        self.executor.shutdown()
        self.node.destroy_node()


def start_node(params: List[str], env: dict, log_path: Path) -> subprocess.Popen:
    cmd = [scan_aligner_executable(), '--ros-args']
    for p in params:
        cmd += ['-p', p]
    log = open(log_path, 'w')
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)


def stop_node(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """Stop a node process as Ctrl-C does (SIGINT, then kill after ``timeout``); its status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


def play_into_node(bag: Path, node_params: List[str], workdir: Path, rate: float,
                   expected: int, env: Optional[dict] = None, node_name: str = 'scan_aligner',
                   startup_timeout: float = 30.0):
    """Start scan_aligner, play ``bag`` into it, return (stamps, poses, node log text)."""
    env = env or hermetic_env()
    for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID',
              'FASTRTPS_DEFAULT_PROFILES_FILE'):
        if k in env:
            os.environ[k] = env[k]
    log_path = workdir / 'scan_aligner.log'
    proc = start_node(node_params, env, log_path)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    rec = player = None
    try:
        rec = PoseRecorder(f'/{node_name}/pose', context=context)
        player = BagPlayer(bag, topics=['/points'] if '/points' in bag_topics(bag) else ['/scan'],
                           rate=rate, context=context)
        deadline = time.monotonic() + startup_timeout
        while True:
            missing = player.wait_for_subscribers(0.5)
            pub_ok = rec.sub is not None and rec.node.count_publishers(
                f'/{node_name}/pose') > 0
            if not missing and pub_ok:
                break
            if proc.poll() is not None:
                raise RuntimeError(f'scan_aligner exited with status {proc.returncode}: '
                                   f'{log_path.read_text()[-2000:]}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'scan_aligner did not subscribe within {startup_timeout} s')
        time.sleep(0.5)          # let the matched endpoints settle
        player.play()
        rec.wait_for(expected, timeout=30.0)
        time.sleep(0.2)
        return (np.array(rec.stamps), np.array(rec.poses).reshape(-1, 4, 4),
                log_path.read_text())
    finally:
        if player is not None:
            player.close()
        if rec is not None:
            rec.close()
        rclpy.try_shutdown(context=context)
        stop_node(proc)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m rangereg_ros.ros.demo', description=__doc__)
    ap.add_argument('--frames', type=int, default=30)
    ap.add_argument('--scene', default='street')
    ap.add_argument('--sensor', default='vlp16')
    ap.add_argument('--rate', type=float, default=0.2,
                    help='playback speed factor (the node must keep up; default 0.2)')
    ap.add_argument('--out', default='out/demo', help='folder for the bag, trajectories, plot')
    args = ap.parse_args(argv)
    t_start = time.monotonic()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix='demo_', dir=out))
    bag = work / 'sequence'
    seq = make_sequence(args.scene, args.sensor, frames=args.frames, seed=0)
    print(f'[1/4] simulating {args.frames} scans ({args.scene}, {args.sensor}) -> {bag}')
    gt_path = write_sequence(bag, seq)
    stamps_gt, poses_gt = seq.ground_truth()
    gt = Trajectory(poses_gt, stamps_gt)
    # the simulation has no robot: publish the sensor's own pose (no extrinsic to wait for)
    params = ['qos.reliability:=reliable', 'qos.depth:=10', 'diagnostics.period:=0.0',
              f'base_frame:={seq.sensor.frame_id}']
    print(f'[2/4] starting {scan_aligner_executable()} and playing the bag into it across DDS '
          f'(rate {args.rate:g})')
    t0 = time.monotonic()
    node_stamps, node_poses, log = play_into_node(bag, params, work, args.rate, args.frames)
    t_node = time.monotonic() - t0
    if len(node_poses) == 0:
        print(log[-3000:], file=sys.stderr)
        print('demo: the node published no pose', file=sys.stderr)
        return 1
    write_tum(out / 'node.tum', node_stamps, node_poses)
    print(f'      node published {len(node_poses)} poses for {args.frames} scans '
          f'({t_node:.1f} s)')
    print('[3/4] running our pipeline offline and kiss-icp on the same scans')
    # the compiled kernels load from numba's disk cache on first use (as kiss-icp's library
    # loads at import): load them first, so that the first scan's time is a scan's
    print(f'      numba kernels loaded in {warm_up():.2f} s (not timed per scan)')
    configs = node_configs()   # the node's default preset, as the node started above
    scans = (InputScan(s.index, s.stamp_s, s.points, s.times, str(s.index))
             for s in read_scans(bag, '/points' if not seq.sensor.planar else '/scan'))
    offline = run_pipeline(scans, configs, crosscheck=True)
    write_tum(out / 'offline.tum', offline.stamps, offline.poses)
    write_tum(out / 'kiss_icp.tum', offline.kiss_stamps, offline.kiss_poses)
    write_tum(out / 'ground_truth.tum', stamps_gt, poses_gt)
    runs = [('scan_aligner node', Trajectory(node_poses, node_stamps), float('nan')),
            ('offline pipeline', Trajectory(np.array(offline.poses), np.array(offline.stamps)),
             offline.ms_per_scan),
            ('kiss-icp', Trajectory(np.array(offline.kiss_poses), np.array(offline.kiss_stamps)),
             offline.kiss_ms_per_scan)]
    evs = [evaluate(tr, gt) for _, tr, _ in runs]
    print('[4/4] evaluation against ground truth '
          f'({evs[0].length_m:.1f} m, {len(poses_gt)} poses; {gt_path})')
    d0 = evs[0].drift
    head = (f'{"method":<20} {"poses":>5} {"ATE al. [m]":>11} {"ATE raw [m]":>11} '
            f'{"RPE/frame [m]":>13} {"drift [%]":>9} {"[deg/100m]":>10} {"ms/scan":>8}')
    print(head)
    print('-' * len(head))
    for (name, tr, ms), ev in zip(runs, evs):
        d = ev.drift
        print(f'{name:<20} {ev.num_matched:>5} {ev.ate_aligned["rmse"]:>11.4f} '
              f'{ev.ate_unaligned["rmse"]:>11.4f} {ev.rpe_frame_translation["rmse"]:>13.4f} '
              f'{d["translation_pct"]:>9.3f} {d["rotation_deg_per_100m"]:>10.3f} '
              f'{ms:>8.1f}')
    print(f'drift: {d0["note"]}')
    # node vs offline (same pipeline, same parameters): per-stamp difference
    off = {round(t, 6): T for t, T in zip(offline.stamps, offline.poses)}
    diffs = [np.linalg.norm(T[:3, 3] - off[round(t, 6)][:3, 3])
             for t, T in zip(node_stamps, node_poses) if round(t, 6) in off]
    if diffs:
        print(f'node vs offline pipeline on the same stamps: max position difference '
              f'{max(diffs):.2e} m over {len(diffs)} poses')
    kp = {round(t, 6): T for t, T in zip(offline.kiss_stamps, offline.kiss_poses)}
    kiss_vs_ours = np.array([np.linalg.norm(T[:3, 3] - kp[round(t, 6)][:3, 3])
                             for t, T in zip(offline.stamps, offline.poses) if round(t, 6) in kp])
    if kiss_vs_ours.size:
        print(f'ours vs kiss-icp on the same scans: mean {kiss_vs_ours.mean():.4f} m, final '
              f'{kiss_vs_ours[-1]:.4f} m')
    png = out / 'demo.png'
    plot(str(png), evs, [r[0] for r in runs])
    print(f'plot {png}; trajectories in {out}/ (TUM); total {time.monotonic() - t_start:.1f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
