"""Throughput of the scan_aligner node across processes (issue 3).

This process publishes simulated 120,000-point clouds of a street canyon (ground, two facades
with recesses, poles) at 10 Hz, stamped with the wall clock, to a ``scan_aligner`` started as
a separate process, and records its ``~/pose`` and ``/diagnostics``. It prints the counts
(published, received by the node, processed, skipped), end-to-end latency (pose arrival minus
scan stamp: transport + decoding + alignment + publishing), the node's resident memory (peak
and its drift over the run), and the trajectory error against the simulated ground truth.

Then (unless ``--offline-scans 0``) the same pipeline, built from the same parameter file,
and kiss-icp run offline in this process over the same simulated scans, one after the other
on each scan, so that their milliseconds per scan are compared under the same machine load
(the load average is printed: other processes share the cores).

    python bench/node_throughput.py [--duration 60] [--rate 10] [--points 120000]
        [--params-file config/node_default.yaml] [--set key:=value ...] [--offline-scans 100]
        [--live-scans]

The clouds are generated before the timed run (``--live-scans`` generates each while
publishing, which costs the publisher most of a core).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import re
import subprocess
import sys
import threading
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from common import STEADY_MALLOC, steady_allocator  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rangereg_ros import messages  # noqa: E402
from rangereg_ros.core.config import flatten, read_yaml_config  # noqa: E402
from rangereg_ros.core.geometry import invert, pose_from_xyzrpy, transform_error  # noqa: E402
from rangereg_ros.eval.crosscheck import KissIcpCrosscheck  # noqa: E402
from rangereg_ros.odometry import ScanPipeline  # noqa: E402
from rangereg_ros.odometry.node_config import node_configs  # noqa: E402
from rangereg_ros.ros.demo import hermetic_env, stop_node  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import Header  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402
import yaml  # noqa: E402


class Street:
    """A straight street canyon along x; the sensor drives along it at 1.73 m height."""

    def __init__(self, seed: int = 0, length: float = 300.0) -> None:
        """Facade recesses and poles from x = -50 m to ``length`` - 50 m (as dense for any)."""
        rng = np.random.default_rng(seed)
        n_recess, n_poles = int(round(60 * length / 300.0)), int(round(40 * length / 300.0))
        self.recess = np.sort(rng.uniform(-50, length - 50, (n_recess, 1)), axis=0) + \
            [[0.0, 3.0]]
        self.poles = np.column_stack([rng.uniform(-50, length - 50, n_poles),
                                      rng.choice([-6.5, 6.5], n_poles)
                                      + rng.normal(0, 0.3, n_poles)])
        self.rng = np.random.default_rng(seed + 1)

    def pose(self, t: float) -> np.ndarray:
        """T_world_sensor at time t: 1 m/s forward with a gentle weave."""
        return pose_from_xyzrpy([1.0 * t, 0.5 * np.sin(0.2 * t), 1.73, 0.0, 0.0,
                                 0.1 * np.cos(0.2 * t)])

    def scan(self, T_world_sensor: np.ndarray, n: int, max_range: float = 40.0) -> np.ndarray:
        """n points on the scene within max_range of the sensor, in the sensor frame."""
        u = self.rng.uniform
        sx = T_world_sensor[0, 3]
        ng, nf = int(0.4 * n), int(0.45 * n)
        npole = n - ng - nf
        ground = np.column_stack([u(sx - max_range, sx + max_range, ng), u(-8, 8, ng),
                                  np.zeros(ng)])
        fx = u(sx - max_range, sx + max_range, nf)
        side = np.where(u(0, 1, nf) < 0.5, -8.0, 8.0)
        inside = ((fx[:, None] > self.recess[:, 0]) & (fx[:, None] < self.recess[:, 1])).any(1)
        facade = np.column_stack([fx, side + np.sign(side) * 0.6 * inside, u(0, 12, nf)])
        near = self.poles[np.abs(self.poles[:, 0] - sx) < max_range]
        k = self.rng.integers(0, len(near), npole)
        a = u(0, 2 * np.pi, npole)
        poles = np.column_stack([near[k, 0] + 0.2 * np.cos(a), near[k, 1] + 0.2 * np.sin(a),
                                 u(0, 5, npole)])
        world = np.concatenate([ground, facade, poles])
        R, t = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
        pts = (world - t) @ R
        return pts + self.rng.normal(0, 0.01, pts.shape)


def rss_kib(pid: int, key: str = 'VmRSS') -> int:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith(key + ':'):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def offline(args, street: 'Street', n: int) -> None:
    """Our pipeline (same parameters as the node) and kiss-icp on the same scans, in turn."""
    if not (os.environ.get('OPENBLAS_NUM_THREADS') or os.environ.get('OMP_NUM_THREADS')):
        threadpool_limits(limits=1, user_api='blas')     # as the node does (scan_aligner.main)
    params = flatten(read_yaml_config(Path(args.params_file)))
    for kv in args.set:
        k, v = kv.split(':=', 1)
        params[k] = yaml.safe_load(v)
    preset = params.pop('preset', 'default')
    configs = node_configs(preset, params)
    p = configs.pipeline
    ours = ScanPipeline(configs.registration, p)
    try:
        kiss = KissIcpCrosscheck(max_range=p.max_range, min_range=p.min_range,
                                 voxel_size=p.max_range / 100.0)
    except Exception as err:   # noqa: B902 - the peer is optional
        print(f'offline: kiss-icp unavailable ({err})')
        kiss = None
    t_ours, t_kiss, err_ours, err_kiss = [], [], [], []
    T0 = street.pose(0.0)
    for i in range(n):
        T = street.pose(i / args.rate)
        pts = street.scan(T, args.points)
        t = time.perf_counter()
        res = ours.process(pts, i / args.rate)
        t_ours.append(time.perf_counter() - t)
        truth = invert(T0) @ T
        err_ours.append(transform_error(res.T_odom_sensor, truth)[0])
        if kiss is not None:
            t = time.perf_counter()
            Tk, _, _ = kiss.update(pts, np.eye(4))
            t_kiss.append(time.perf_counter() - t)
            err_kiss.append(transform_error(Tk, truth)[0])
    a = np.array(t_ours[1:]) * 1e3
    print(f'offline, {n} scans of the same scene ({preset} + {args.params_file}, one BLAS '
          f'thread as in the node), load average '
          f'{os.getloadavg()[0]:.2f}:')
    print(f'  ours      {a.mean():6.1f} ms/scan (p50 {np.percentile(a, 50):.1f}, p95 '
          f'{np.percentile(a, 95):.1f})  final error {err_ours[-1]:.3f} m, max '
          f'{max(err_ours):.3f} m')
    if t_kiss:
        b = np.array(t_kiss[1:]) * 1e3
        print(f'  kiss-icp  {b.mean():6.1f} ms/scan (p50 {np.percentile(b, 50):.1f}, p95 '
              f'{np.percentile(b, 95):.1f})  final error {err_kiss[-1]:.3f} m, max '
              f'{max(err_kiss):.3f} m  (voxel {p.max_range / 100.0:g} m)')
        print(f'  ratio ours / kiss-icp: {a.mean() / b.mean():.2f}')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--rate', type=float, default=10.0)
    ap.add_argument('--points', type=int, default=120000)
    ap.add_argument('--params-file', default=str(REPO / 'config' / 'node_default.yaml'))
    ap.add_argument('--set', action='append', default=[], metavar='KEY:=VALUE')
    ap.add_argument('--live-scans', action='store_true',
                    help='generate each scan while publishing (costs the publisher most of a '
                    'core) instead of before the timed run')
    ap.add_argument('--offline-scans', type=int, default=100,
                    help='scans for the offline comparison with kiss-icp (0 skips it)')
    args = ap.parse_args()
    load0 = os.getloadavg()

    env = hermetic_env()
    for k in STEADY_MALLOC:              # the node runs as a user would start it
        env.pop(k, None)
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID',
                                           'FASTRTPS_DEFAULT_PROFILES_FILE')})
    cmd = [sys.executable, '-m', 'rangereg_ros.ros.scan_aligner', '--ros-args',
           '--params-file', args.params_file, '-p', 'diagnostics.period:=0.5',
           # no robot here, so no /tf_static extrinsic: do not wait for one
           '-p', 'extrinsic.timeout:=0.0',
           '-r', '__ns:=/bench']
    for kv in args.set:
        cmd += ['-p', kv]
    t_spawn = time.monotonic()
    node_proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
    # the node's log, drained as it comes (a full pipe would block the node's logging)
    node_log: list = []
    threading.Thread(target=lambda: node_log.extend(iter(node_proc.stderr.readline, '')),
                     daemon=True).start()
    rclpy.init(args=[])   # our own argv (--set k:=v) is not ROS arguments
    node = rclpy.create_node('throughput_publisher', start_parameter_services=False)
    pub = node.create_publisher(PointCloud2, '/bench/points', qos_profile_sensor_data)
    latencies, poses, diag, proc_ms, lat_stamps, map_ms = [], {}, {}, [], [], []

    def on_pose(msg: PoseStamped) -> None:
        stamp = messages.stamp_to_sec(msg.header.stamp)
        latencies.append(time.time() - stamp)
        lat_stamps.append(stamp)
        poses[round(stamp, 9)] = messages.pose_to_matrix(msg.pose)

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if 'scan alignment' in st.name:
                values = {kv.key: kv.value for kv in st.values}
                if 'processing_time_ms' in values and values.get('processed') != \
                        diag.get('processed'):
                    proc_ms.append(float(values['processing_time_ms']))
                    if 'map_update_ms' in values:
                        map_ms.append(float(values['map_update_ms']))
                diag.update(values)

    node.create_subscription(PoseStamped, '/bench/scan_aligner/pose', on_pose, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + 60
    while (pub.get_subscription_count() == 0
           or node.count_publishers('/bench/scan_aligner/pose') == 0):
        executor.spin_once(timeout_sec=0.1)
        if time.monotonic() > deadline or node_proc.poll() is not None:
            time.sleep(0.5)
            print('scan_aligner did not start:', ''.join(node_log) if
                  node_proc.poll() is not None else 'timeout', file=sys.stderr)
            node_proc.kill()
            return 1
    t_up = time.monotonic() - t_spawn
    time.sleep(1.0)    # let discovery settle so the first clouds are not lost

    # the scene outlasts the drive (1 m/s) and the sensor's 40 m of sight
    street = Street(length=max(300.0, args.duration + 150.0))
    truth = {}
    published = [0]
    mem = []
    stop = threading.Event()

    period = 1.0 / args.rate
    n_total = int(round(args.duration * args.rate))
    clouds = []
    if not args.live_scans:
        # ray-casting a scan takes a good part of a core; done before the timed run, the
        # publisher only stamps and sends, so the bench measures the node
        t = time.perf_counter()
        for i in range(n_total):
            clouds.append(messages.points_to_cloud(
                street.scan(street.pose(i * period), args.points), Header(frame_id='lidar')))
        print(f'pre-generated {n_total} clouds in {time.perf_counter() - t:.1f} s')
    cpu = {}

    def publish_loop() -> None:
        t0 = time.monotonic()
        cpu['start'] = (time.process_time(), t0)
        nxt = clouds[0] if clouds else messages.points_to_cloud(
            street.scan(street.pose(0.0), args.points), Header(frame_id='lidar'))
        for i in range(n_total):
            sim_t = i * period
            T = street.pose(sim_t)
            msg = nxt
            target = t0 + i * period
            while time.monotonic() < target:
                time.sleep(max(0.0, min(0.002, target - time.monotonic())))
            messages.sec_to_stamp(time.time(), msg.header.stamp)
            truth[round(messages.stamp_to_sec(msg.header.stamp), 9)] = T
            pub.publish(msg)
            published[0] += 1
            if i % int(args.rate) == 0:
                mem.append((time.monotonic() - t0, rss_kib(node_proc.pid)))
            if i + 1 < n_total:
                if clouds:
                    clouds[i] = None          # free what was sent
                    nxt = clouds[i + 1]
                else:
                    nxt = messages.points_to_cloud(street.scan(
                        street.pose(sim_t + period), args.points), Header(frame_id='lidar'))
        cpu['end'] = (time.process_time(), time.monotonic())
        stop.set()

    def publish_all() -> None:
        try:
            publish_loop()
        finally:
            stop.set()     # also when the loop fails: the main thread stops spinning

    th = threading.Thread(target=publish_all, daemon=True)
    th.start()
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)
    end = time.monotonic() + 5.0          # drain the last poses and diagnostics
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    peak = rss_kib(node_proc.pid, 'VmHWM')
    stop_node(node_proc)
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()

    lat = np.array(latencies) * 1e3
    print(f'clouds: {args.points} points ({args.points * 12 / 1e6:.2f} MB, x, y, z float32), '
          f'{args.rate:g} Hz for {args.duration:g} s; node params: {args.params_file} '
          f'{" ".join(args.set)}')
    print(f'published {published[0]}  received by node {diag.get("received", "?")}  '
          f'processed {diag.get("processed", "?")}  skipped {diag.get("skipped", "?")}  '
          f'dropped invalid {diag.get("dropped_invalid", "?")}  failed {diag.get("failed", "?")}'
          f'  poses back {len(poses)}')
    ready = [m.group(1) for m in map(re.compile(r'ready ([0-9.]+) s after the process').search,
                                     node_log) if m]
    print(f'start-up: the node ready {ready[0] + " s" if ready else "(not logged)"} after its '
          f'process started, by its own log; discovered by this process (its publishers) '
          f'after {t_up:.2f} s' + (f'; the first cloud\'s pose came back after {lat[0]:.0f} ms'
                                   if lat.size else ''))
    if lat.size:
        print(f'end-to-end latency ms: p50 {np.percentile(lat, 50):.1f}  '
              f'p95 {np.percentile(lat, 95):.1f}  max {lat.max():.1f}')
        worst = np.argsort(-lat)[:6]
        t_first = lat_stamps[0]
        print('  slowest poses (ms at s into the run): ' + ', '.join(
            f'{lat[i]:.0f} at {lat_stamps[i] - t_first:.1f}' for i in sorted(worst)))
    if proc_ms:
        pm = np.array(proc_ms)
        print(f'node processing time per scan (decode + align, to the pose; {len(pm)} '
              f'diagnostics samples): p50 {np.percentile(pm, 50):.1f} ms  p95 '
              f'{np.percentile(pm, 95):.1f} ms  max {pm.max():.1f} ms; map points '
              f'{diag.get("map_points")}')
    if map_ms:
        mm = np.array(map_ms)
        print(f'  then the local map update, after the pose is published: p50 '
              f'{np.percentile(mm, 50):.1f} ms  p95 {np.percentile(mm, 95):.1f} ms  max '
              f'{mm.max():.1f} ms')
    if 'end' in cpu:
        busy = (cpu['end'][0] - cpu['start'][0]) / (cpu['end'][1] - cpu['start'][1])
        print(f'publisher process CPU during the run: {100 * busy:.0f} % of a core '
              f'({"scans generated live" if args.live_scans else "scans pre-generated"})')
    print(f'load average (1 min) at start {load0[0]:.2f}, at end {os.getloadavg()[0]:.2f} '
          f'({os.cpu_count()} cores)')
    if mem:
        m = np.array(mem, dtype=float)
        thirds = [m[(m[:, 0] >= m[-1, 0] * a / 3) & (m[:, 0] <= m[-1, 0] * (a + 1) / 3),
                    1].mean() / 1024 for a in range(3)]
        print(f'node memory: peak RSS {peak / 1024:.0f} MiB; mean RSS by third of the run '
              f'{thirds[0]:.0f} / {thirds[1]:.0f} / {thirds[2]:.0f} MiB')
    common = sorted(set(poses) & {round(k, 9) for k in truth})
    if len(common) >= 2:
        T0 = truth[common[0]]
        P0 = poses[common[0]]
        errs = [transform_error(invert(P0) @ poses[s], invert(T0) @ truth[s])[0]
                for s in common]
        dist = np.linalg.norm(truth[common[-1]][:3, 3] - T0[:3, 3])
        print(f'trajectory: {len(common)} poses over {dist:.1f} m, final error '
              f'{errs[-1]:.3f} m, max {max(errs):.3f} m')
    sys.stdout.flush()
    if args.offline_scans > 0:
        offline(args, Street(), args.offline_scans)
    return 0


if __name__ == '__main__':
    steady_allocator()          # offline(): kiss-icp in this process, the same malloc for both
    sys.exit(main())
