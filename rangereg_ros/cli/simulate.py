"""
``rangereg simulate OUT``: a simulated LiDAR (or 2D laser) sequence as a rosbag2.

Writes ``sensor_msgs/PointCloud2`` on ``/points`` (``sensor_msgs/LaserScan`` on ``/scan`` for
``laser2d``) and ``geometry_msgs/PoseStamped`` ground truth on ``/ground_truth`` (sensor pose
in frame ``world``, the first scan's sensor frame), plus the same poses as a TUM file
(``OUT/ground_truth.tum`` unless ``--tum`` says otherwise).

``--sweep --time-convention NAME`` writes the per-point times as a driver would
(:data:`TIME_CONVENTIONS`): field name, type, unit, relative or absolute, and the header stamp
at the sweep's start or end. The points are the same whatever the convention. When the stamp
is not the sweep's middle, the ground truth (topic and file) has each scan's pose at its stamp
and at its sweep's middle, the instant of ``rangereg odometry``'s deskewed poses, so that a
trajectory at either instant finds its match.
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

#: Per-point time conventions of real drivers: name -> (field, numpy type, unit, origin,
#: header stamp at the sweep's). origin 'stamp': relative to the header stamp (so <= 0 when
#: the stamp is the end); 'absolute': seconds or nanoseconds since the epoch.
TIME_CONVENTIONS = {
    'sim': ('time', 'f4', 's', 'stamp', 'mid'),                 # this simulator's default
    'ouster': ('t', 'u4', 'ns', 'stamp', 'start'),              # Ouster: ns since scan start
    'velodyne': ('time', 'f4', 's', 'stamp', 'start'),          # s after the first firing
    'velodyne_end': ('time', 'f4', 's', 'stamp', 'end'),        # stamp at the last firing
    'hesai': ('timestamp', 'f8', 's', 'absolute', 'start'),     # Hesai / Robosense
    # Livox ROS driver 2: absolute ns in a float64 (PointField has no 64-bit integer type)
    'livox': ('timestamp', 'f8', 'ns', 'absolute', 'start'),
    'stamps_end': ('stamps', 'f8', 's', 'absolute', 'end'),
    'offset_time': ('offset_time', 'u4', 'ns', 'stamp', 'start'),   # Livox CustomMsg
}


def time_column(times: np.ndarray, stamp: float, convention: str) -> tuple:
    """(field, values) of per-point ``times`` (s after ``stamp``) in a driver's convention."""
    if convention not in TIME_CONVENTIONS:
        raise ValueError(f'unknown time convention {convention!r}; choose one of '
                         f'{", ".join(TIME_CONVENTIONS)}')
    name, code, unit, origin, _ = TIME_CONVENTIONS[convention]
    times = np.asarray(times, dtype=np.float64)
    if unit == 's':
        values = times + (float(stamp) if origin == 'absolute' else 0.0)
    else:
        values = np.round(times * 1e9).astype(np.int64)
        if origin == 'absolute':
            values = values + int(round(float(stamp) * 1e9))   # exact, then cast
        if code.startswith('u') and values.size and values.min() < 0:
            raise ValueError(f'{convention}: {name} is unsigned but a time is before the stamp')
    return name, values.astype(code)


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
    p.add_argument('--time-convention', choices=list(TIME_CONVENTIONS), default=None,
                   help='with --sweep: per-point times and header stamp as a driver writes '
                   'them (field type unit origin, stamp at the sweep\'s): ' + '; '.join(
                       f'{k}: {" ".join(v[:4])}, {v[4]}' for k, v in TIME_CONVENTIONS.items())
                   + ' (default sim)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3')
    p.add_argument('--tum', metavar='FILE', help='ground-truth TUM file (default '
                   'OUT/ground_truth.tum)')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    return p


def scan_records(seq: Sequence, ts, progress=None, time_convention: str = None):
    """Yield bag records (topic, type, log time ns, message) of a simulated sequence."""
    sensor = seq.sensor
    # A swept scan is logged when its sweep ends (for spinning sensors).
    end_s = 0.5 * sensor.period - seq.simulator.stamp_offset
    for sc in seq.scans():
        ns = int(round(sc.stamp * 1e9))
        log_ns = ns + int(round(end_s * 1e9)) if seq.sweep else ns
        yield ('/points' if not sensor.planar else '/scan',
               *_scan_msg(sc, seq, ts, log_ns, time_convention))
        yield ('/ground_truth', 'geometry_msgs/msg/PoseStamped', log_ns,
               pose_message(ts, sc.stamp, WORLD_FRAME, sc.T_world_sensor))
        if _sweep_middle_offset(seq):
            mid = sc.stamp - seq.simulator.stamp_offset
            yield ('/ground_truth', 'geometry_msgs/msg/PoseStamped', log_ns,
                   pose_message(ts, mid, WORLD_FRAME, seq.simulator.pose_at([mid])[0]))
        if progress is not None:
            progress(sc)


def _sweep_middle_offset(seq: Sequence) -> float:
    """Return the seconds from a swept 3-D scan's sweep middle to its stamp (0: the same)."""
    return seq.simulator.stamp_offset if seq.sweep and not seq.sensor.planar else 0.0


def ground_truth(seq: Sequence):
    """Return the ground truth written (stamps, poses): at the stamps and sweeps' middles."""
    stamps, poses = seq.ground_truth()
    off = _sweep_middle_offset(seq)
    if off:
        mids = stamps - off
        stamps = np.concatenate([stamps, mids])
        poses = np.concatenate([poses, seq.simulator.pose_at(mids)])
        order = np.argsort(stamps, kind='stable')
        stamps, poses = stamps[order], poses[order]
    return stamps, poses


def _scan_msg(sc: SimScan, seq: Sequence, ts, log_ns: int, time_convention: str = None):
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
        name, values = time_column(sc.times, sc.stamp, time_convention or 'sim')
        cols[name] = values
    return 'sensor_msgs/msg/PointCloud2', log_ns, cloud_message(ts, sc.stamp, s.frame_id, cols)


def write_sequence(out, seq: Sequence, storage: str = 'sqlite3', tum=None,
                   progress=None, time_convention: str = None) -> Path:
    """
    Write a simulated sequence to a bag folder ``out`` and its TUM file; returns its path.

    ``time_convention`` (:data:`TIME_CONVENTIONS`) encodes a swept sequence's per-point
    times; build the sequence with that convention's ``sweep_stamp`` (as ``run`` does).
    """
    out = Path(out)
    if out.exists():
        raise FileExistsError(17, 'File exists (choose a new output path)', str(out))
    write_bag(out, scan_records(seq, typestore('ros2'), progress, time_convention),
              storage=storage)
    stamps, poses = ground_truth(seq)
    tum_path = Path(tum) if tum else out / 'ground_truth.tum'
    write_tum(tum_path, stamps, poses)
    return tum_path


def run(args) -> int:
    if args.frames < 1:
        raise ValueError(f'--frames must be >= 1, got {args.frames}')
    if not args.rate > 0:
        raise ValueError(f'--rate must be > 0, got {args.rate}')
    conv = args.time_convention
    if conv is not None and not args.sweep:
        raise ValueError('--time-convention needs --sweep (static scans carry no times)')
    if conv is not None and SENSORS[args.sensor].planar:
        raise ValueError(f'--time-convention applies to 3-D LiDARs; {args.sensor} writes '
                         'LaserScan (times from time_increment)')
    seq = make_sequence(args.scene, args.sensor, frames=args.frames, sweep=args.sweep,
                        seed=args.seed, rate=args.rate,
                        sweep_stamp=TIME_CONVENTIONS[conv][4] if conv else None)
    t0 = time.monotonic()

    def progress(sc: SimScan) -> None:
        if args.quiet:
            return
        k = sc.index + 1
        rate = k / max(time.monotonic() - t0, 1e-9)
        sys.stderr.write(f'\r[simulate] {k}/{args.frames} scans  {sc.points.shape[0]} points'
                         f'  {rate:.1f} scans/s')
        sys.stderr.flush()

    tum = write_sequence(args.out, seq, args.storage, args.tum, progress, conv)
    if not args.quiet:
        sys.stderr.write('\n')
    _, poses = seq.ground_truth()
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    topic = '/scan' if seq.sensor.planar else '/points'
    print(f'wrote {args.out} ({args.storage}): {args.frames} scans on {topic}, '
          f'/ground_truth, path {length:.1f} m; ground truth {tum}')
    return 0
