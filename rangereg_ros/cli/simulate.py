"""
``rangereg simulate OUT``: a simulated LiDAR (or 2D laser) sequence as a rosbag2.

Writes ``sensor_msgs/PointCloud2`` on ``/points`` (``sensor_msgs/LaserScan`` on ``/scan`` for
``laser2d``) and ``geometry_msgs/PoseStamped`` ground truth on ``/ground_truth`` (sensor pose
in frame ``world``, the first scan's sensor frame), plus the same poses as a TUM file
(``OUT/ground_truth.tum`` unless ``--tum`` says otherwise).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time

import numpy as np
from rangereg_ros.bag import cloud_message, laserscan_message, pose_message, typestore, write_bag
from rangereg_ros.eval.trajectory import write_tum
from rangereg_ros.sim.simulate import make_sequence, SCENES, SENSORS, Sequence, SimScan

WORLD_FRAME = 'world'


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'simulate', help='simulate a LiDAR / laser sequence into a rosbag2',
        description='Ray-cast a range sensor moving through an analytic scene and write the '
        'scans and the ground-truth poses to a rosbag2 (and a TUM file).')
    p.add_argument('out', metavar='OUT', help='output bag folder (must not exist)')
    p.add_argument('--scene', choices=sorted(SCENES), default='street')
    p.add_argument('--sensor', choices=sorted(SENSORS), default='vlp16')
    p.add_argument('--frames', type=int, default=50, help='number of scans (default 50)')
    p.add_argument('--rate', type=float, default=10.0, help='scans per second (default 10)')
    p.add_argument('--sweep', action='store_true',
                   help='move during the sweep; points carry a time field')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3')
    p.add_argument('--tum', metavar='FILE', help='ground-truth TUM file (default '
                   'OUT/ground_truth.tum)')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    return p


def scan_records(seq: Sequence, ts, progress=None):
    """Yield bag records (topic, type, log time ns, message) of a simulated sequence."""
    sensor = seq.sensor
    for sc in seq.scans():
        ns = int(round(sc.stamp * 1e9))
        # A swept scan is logged when its sweep ends.
        log_ns = ns + int(0.5 * sensor.period * 1e9) if seq.sweep else ns
        yield '/points' if not sensor.planar else '/scan', *_scan_msg(sc, seq, ts, log_ns)
        yield ('/ground_truth', 'geometry_msgs/msg/PoseStamped', log_ns,
               pose_message(ts, sc.stamp, WORLD_FRAME, sc.T_world_sensor))
        if progress is not None:
            progress(sc)


def _scan_msg(sc: SimScan, seq: Sequence, ts, log_ns: int):
    s = seq.sensor
    if s.planar:
        n = sc.ranges.size
        tinc = s.period * s.fov_deg / 360.0 / max(1, n - 1) if seq.sweep else 0.0
        msg = laserscan_message(ts, sc.stamp, s.frame_id, sc.angle_min, sc.angle_increment,
                                sc.ranges, s.min_range, s.max_range, sc.range_intensity,
                                scan_time=s.period, time_increment=tinc)
        return 'sensor_msgs/msg/LaserScan', log_ns, msg
    cols = {'x': sc.points[:, 0].astype(np.float32), 'y': sc.points[:, 1].astype(np.float32),
            'z': sc.points[:, 2].astype(np.float32),
            'intensity': sc.intensity.astype(np.float32), 'ring': sc.ring.astype(np.uint16)}
    if sc.times is not None:
        cols['time'] = sc.times.astype(np.float32)
    return 'sensor_msgs/msg/PointCloud2', log_ns, cloud_message(ts, sc.stamp, s.frame_id, cols)


def write_sequence(out, seq: Sequence, storage: str = 'sqlite3', tum=None,
                   progress=None) -> Path:
    """Write a simulated sequence to a bag folder ``out`` and its TUM file; returns its path."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(17, 'File exists (choose a new output path)', str(out))
    write_bag(out, scan_records(seq, typestore('ros2'), progress), storage=storage)
    stamps, poses = seq.ground_truth()
    tum_path = Path(tum) if tum else out / 'ground_truth.tum'
    write_tum(tum_path, stamps, poses)
    return tum_path


def run(args) -> int:
    if args.frames < 1:
        raise ValueError(f'--frames must be >= 1, got {args.frames}')
    if not args.rate > 0:
        raise ValueError(f'--rate must be > 0, got {args.rate}')
    seq = make_sequence(args.scene, args.sensor, frames=args.frames, sweep=args.sweep,
                        seed=args.seed, rate=args.rate)
    t0 = time.monotonic()

    def progress(sc: SimScan) -> None:
        if args.quiet:
            return
        k = sc.index + 1
        rate = k / max(time.monotonic() - t0, 1e-9)
        sys.stderr.write(f'\r[simulate] {k}/{args.frames} scans  {sc.points.shape[0]} points'
                         f'  {rate:.1f} scans/s')
        sys.stderr.flush()

    tum = write_sequence(args.out, seq, args.storage, args.tum, progress)
    if not args.quiet:
        sys.stderr.write('\n')
    _, poses = seq.ground_truth()
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    topic = '/scan' if seq.sensor.planar else '/points'
    print(f'wrote {args.out} ({args.storage}): {args.frames} scans on {topic}, '
          f'/ground_truth, path {length:.1f} m; ground truth {tum}')
    return 0
