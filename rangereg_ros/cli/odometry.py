"""
``rangereg odometry INPUT``: the node's pipeline, offline, over a bag or a folder of scans.

The configuration is built exactly as the ``scan_aligner`` node builds it from its parameters
(:class:`rangereg_ros.ros.parameters.ParameterSchema`: preset, then ``--set`` overrides with
the node's dotted names), and every scan goes through the same
:class:`rangereg_ros.odometry.ScanPipeline`, decoded by the same converters. With
``--crosscheck`` kiss-icp (Vizzo et al., RA-L 2023) runs on the same decoded scans; its
trajectory is written beside ours with the per-scan deviation.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
import sys
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple

import numpy as np

from rangereg_ros.core.types import ConfigError, FileFormatError, RegistrationError
from rangereg_ros.odometry.node_config import node_configs


@dataclass
class InputScan:
    index: int
    stamp_s: float
    points: np.ndarray
    times: Optional[np.ndarray]
    name: str
    error: str = ''          # set (points empty) when the scan could not be read


@dataclass
class OdometryRun:
    """Trajectory of one run (ours and optionally kiss-icp's) with timings and counts."""

    stamps: List[float] = field(default_factory=list)
    poses: List[np.ndarray] = field(default_factory=list)
    seconds: List[float] = field(default_factory=list)
    kiss_stamps: List[float] = field(default_factory=list)
    kiss_poses: List[np.ndarray] = field(default_factory=list)
    kiss_seconds: List[float] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    total_input: int = 0

    @property
    def ms_per_scan(self) -> float:
        return 1000.0 * float(np.mean(self.seconds)) if self.seconds else float('nan')

    @property
    def kiss_ms_per_scan(self) -> float:
        return 1000.0 * float(np.mean(self.kiss_seconds)) if self.kiss_seconds else float('nan')


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'odometry', help="run the node's odometry pipeline offline over a bag or scan folder",
        description="Run the scan_aligner node's pipeline (same code, same parameters) over "
        'a rosbag2 / ROS 1 bag (PointCloud2 or LaserScan) or a folder of scans (PLY, PCD, '
        'KITTI .bin, XYZ), as fast as it goes, and write the trajectory.')
    p.add_argument('input', metavar='INPUT', help='bag (rosbag2 folder or .bag) or scan folder')
    p.add_argument('--topic', help='scan topic in the bag (default: the only scan topic)')
    from rangereg_ros.odometry import NODE_DEFAULT_PRESET
    p.add_argument('--config', default=NODE_DEFAULT_PRESET, metavar='PRESET_OR_YAML',
                   help='preset name or YAML file, as the node\'s preset parameter '
                   f'(default: {NODE_DEFAULT_PRESET}, as the node)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a parameter by its dotted name (YAML value), repeatable')
    p.add_argument('--out', metavar='FILE', help='trajectory file (default odometry.tum or '
                   'odometry.kitti)')
    p.add_argument('--format', choices=('tum', 'kitti'), default='tum')
    p.add_argument('--crosscheck', action='store_true',
                   help='also run kiss-icp on the same scans; writes OUT.kiss_icp.* and '
                   'OUT.deviation.csv')
    p.add_argument('--gt', metavar='FILE', help='ground truth (TUM/KITTI) to evaluate against '
                   '(default: the bag\'s /ground_truth topic when present)')
    p.add_argument('--scan-rate', type=float, default=10.0,
                   help='stamps for a scan folder: index / rate [s] (default 10 Hz)')
    p.add_argument('--limit', type=int, default=0, help='process at most N scans')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


# --------------------------------------------------------------------------------------------
# Configuration (the node's)
# --------------------------------------------------------------------------------------------

def parse_sets(items: Iterable[str]) -> Dict[str, Any]:
    """``KEY=VALUE`` strings -> {key: YAML-parsed value} (as ``-p key:=value``)."""
    import yaml
    out = {}
    for item in items:
        if '=' not in item:
            raise ConfigError(f'--set {item!r}: expected KEY=VALUE')
        k, v = item.split('=', 1)
        k = k.strip()
        if not k:
            raise ConfigError(f'--set {item!r}: empty key')
        try:
            out[k] = yaml.safe_load(v) if v.strip() else ''
        except yaml.YAMLError:
            out[k] = v
    return out


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------

def _warn(msg: str) -> None:
    sys.stderr.write(f'\nrangereg odometry: warning: {msg}\n')


def folder_scans(folder: Path, scan_rate: float, on_skip: Callable[[str], None]
                 ) -> Tuple[int, Iterator[InputScan]]:
    """List a folder's scans (by name) read with the core reader; unreadable ones skipped."""
    from rangereg_ros.core.io import CLOUD_EXTENSIONS, read_cloud
    exts = {e.lower() for e in CLOUD_EXTENSIONS}
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts)
    if not files:
        raise FileFormatError(f'{folder}: no scan files ({", ".join(sorted(exts))})')

    def gen():
        for i, f in enumerate(files):
            try:
                cloud = read_cloud(f)
            except (FileFormatError, OSError, ValueError) as err:
                yield InputScan(i, i / scan_rate, np.zeros((0, 3)), None, f.name,
                                error=f'{f.name}: {err}; skipped')
                continue
            times = None
            for name in ('time', 't', 'timestamp'):
                if name in cloud.fields:
                    times = np.asarray(cloud.fields[name], dtype=float).reshape(-1)
                    break
            yield InputScan(i, i / scan_rate, cloud.points, times, f.name)
    return len(files), gen()


def bag_scans(path: Path, topic: Optional[str], with_times: bool,
              on_skip: Callable[[str], None]) -> Tuple[int, Iterator[InputScan]]:
    from rangereg_ros.bag import _Bag, read_scans, scan_topic
    with _Bag(path) as bag:
        name, _ = scan_topic(bag.topics, topic, bag.path)
        total = sum(c.msgcount for c in bag.reader.connections if c.topic == name)

    def gen():
        for s in read_scans(path, name, with_times, on_skip=lambda i, r: on_skip(r)):
            yield InputScan(s.index, s.stamp_s, s.points, s.times, f'{name}[{s.index}]')
    return total, gen()


def open_input(path, topic=None, with_times=True, scan_rate=10.0, on_skip=_warn):
    from rangereg_ros.bag import is_bag
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(2, 'No such file or directory', str(p))
    looks_like_bag = is_bag(p) or p.suffix in ('.bag', '.db3', '.mcap') or (
        p.is_dir() and (any(p.glob('*.db3')) or any(p.glob('*.mcap'))))
    if looks_like_bag:
        return bag_scans(p, topic, with_times, on_skip)
    if p.is_dir():
        if topic:
            raise ValueError('--topic applies to bags, but INPUT is a folder of scans')
        if not scan_rate > 0:
            raise ValueError(f'--scan-rate must be > 0, got {scan_rate}')
        return folder_scans(p, scan_rate, on_skip)
    raise FileFormatError(f'{p}: not a bag or a folder of scans')


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------

def run_pipeline(scans: Iterable[InputScan], configs, crosscheck: bool = False,
                 total: int = 0, progress: Optional[Callable[[int, int, OdometryRun], None]]
                 = None, on_skip: Callable[[str], None] = _warn, limit: int = 0,
                 kiss_voxel: Optional[float] = None) -> OdometryRun:
    """Process scans with the node's ScanPipeline (and kiss-icp); returns the trajectories."""
    from rangereg_ros.eval.crosscheck import KissIcpCrosscheck
    from rangereg_ros.odometry import ScanPipeline
    pipe = ScanPipeline(configs.registration, configs.pipeline)
    p = configs.pipeline
    out = OdometryRun()
    kiss = None
    for k, scan in enumerate(scans):
        if limit and out.total_input >= limit:
            break
        out.total_input += 1
        if scan.error:
            out.skipped.append(scan.error)
            on_skip(scan.error)
            continue
        t0 = time.perf_counter()
        res = None
        try:
            res = pipe.process(scan.points, scan.stamp_s, times=scan.times)
        except (ValueError, RegistrationError) as err:
            msg = f'{scan.name} at {scan.stamp_s:.3f} s: {err}; skipped'
            out.skipped.append(msg)
            on_skip(msg)
        if res is not None:
            out.seconds.append(time.perf_counter() - t0)
            out.stamps.append(res.stamp_s)
            out.poses.append(res.T_odom_sensor)
        # kiss-icp sees every decoded scan, whether or not ours aligned it.
        if crosscheck and scan.points.shape[0] > 0:
            use_t = p.deskew and scan.times is not None
            if kiss is None:
                voxel = kiss_voxel or configs.node.get('crosscheck.voxel_size') or \
                    p.max_range / 100.0
                kiss = KissIcpCrosscheck(max_range=p.max_range, min_range=p.min_range,
                                         voxel_size=voxel, deskew=use_t)
            anchor = res.T_odom_sensor if res is not None else (
                pipe.pose if pipe.pose is not None else pipe.T_initial)
            t1 = time.perf_counter()
            try:
                T, _, _ = kiss.update(scan.points, anchor, scan.times if use_t else None)
            except (RuntimeError, ValueError) as err:
                on_skip(f'{scan.name}: kiss-icp failed ({err})')
                continue
            out.kiss_seconds.append(time.perf_counter() - t1)
            out.kiss_stamps.append(scan.stamp_s)
            out.kiss_poses.append(T)
        if progress is not None:
            progress(out.total_input, total, out)
    return out


def progress_bar(stream=None, every_s: float = 0.25):
    stream = stream or sys.stderr
    state = {'t0': time.monotonic(), 'last': 0.0}

    def show(done: int, total: int, run: OdometryRun, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - state['last'] < every_s:
            return
        state['last'] = now
        rate = done / max(now - state['t0'], 1e-9)
        width = 30
        frac = done / total if total else 0.0
        bar = '#' * int(width * min(frac, 1.0))
        extra = f'  kiss-icp {run.kiss_ms_per_scan:.0f} ms' if run.kiss_seconds else ''
        stream.write(f'\r[{bar:<{width}}] {done}/{total or "?"} scans  {rate:5.1f} scans/s  '
                     f'{run.ms_per_scan:.0f} ms/scan{extra}')
        if final:
            stream.write('\n')
        stream.flush()
    return show


def sibling(out: Path, tag: str, ext: str) -> Path:
    return out.with_name(f'{out.stem}.{tag}{ext}')


def run(args) -> int:
    from rangereg_ros.eval.trajectory import (deviation, evaluate, read_trajectory, Trajectory,
                                              write_trajectory)
    configs = node_configs(args.config, parse_sets(args.set))
    if args.limit < 0:
        raise ValueError(f'--limit must be >= 0, got {args.limit}')
    total, scans = open_input(args.input, args.topic, configs.pipeline.deskew, args.scan_rate)
    bar = None if args.quiet else progress_bar()
    result = run_pipeline(scans, configs, args.crosscheck, total=total, progress=bar,
                          limit=args.limit)
    if bar is not None:
        bar(result.total_input, total, result, final=True)
    if not result.poses:
        raise ValueError(f'{args.input}: no scan could be processed '
                         f'({len(result.skipped)} skipped)')
    out = Path(args.out or f'odometry.{args.format}')
    stamps = np.array(result.stamps)
    poses = np.array(result.poses)
    write_trajectory(out, stamps, poses, args.format)
    n_ok = len(result.poses)
    print(f'{n_ok} of {result.total_input} scans aligned ({len(result.skipped)} skipped), '
          f'{result.ms_per_scan:.1f} ms/scan; trajectory {out}')
    kiss_path = None
    if args.crosscheck:
        kp = np.array(result.kiss_poses).reshape(-1, 4, 4)
        kstamps = np.array(result.kiss_stamps)
        kiss_path = sibling(out, 'kiss_icp', out.suffix)
        write_trajectory(kiss_path, kstamps, kp, args.format)
        # per-scan deviation on the scans both aligned
        kidx = {round(t, 9): i for i, t in enumerate(kstamps)}
        both = [(i, kidx[round(t, 9)]) for i, t in enumerate(stamps) if round(t, 9) in kidx]
        bi = np.array([b[0] for b in both], dtype=int)
        bk = np.array([b[1] for b in both], dtype=int)
        dt, dr = deviation(poses[bi], kp[bk])
        dev_path = sibling(out, 'deviation', '.csv')
        with open(dev_path, 'w') as fh:
            fh.write('stamp,translation_m,rotation_deg\n')
            for t, a, b in zip(stamps[bi], dt, np.degrees(dr)):
                fh.write(f'{t:.9f},{a:.6f},{b:.6f}\n')
        print(f'kiss-icp: {len(kp)} scans, {result.kiss_ms_per_scan:.1f} ms/scan; trajectory '
              f'{kiss_path}; '
              f'deviation from ours: mean {dt.mean():.4f} m, max {dt.max():.4f} m, final '
              f'{dt[-1]:.4f} m / {np.degrees(dr[-1]):.3f} deg ({dev_path})')
    gt = _ground_truth(args)
    if gt is not None:
        from rangereg_ros.cli.evaluate import format_table
        est = Trajectory(poses, stamps if args.format == 'tum' or gt.stamps is not None
                         else None)
        print(format_table(evaluate(est, gt), 'ours vs ground truth'))
        if kiss_path is not None:
            print(format_table(evaluate(read_trajectory(kiss_path, args.format), gt),
                               'kiss-icp vs ground truth'))
    return 0


def _ground_truth(args):
    from rangereg_ros.eval.trajectory import read_trajectory, Trajectory
    if args.gt:
        return read_trajectory(args.gt)
    from rangereg_ros.bag import bag_topics, is_bag, read_poses
    if is_bag(args.input):
        topics = bag_topics(args.input)
        if topics.get('/ground_truth') == 'geometry_msgs/msg/PoseStamped':
            stamps, poses = read_poses(args.input, '/ground_truth')
            return Trajectory(poses, stamps)
    return None
