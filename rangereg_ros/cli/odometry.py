"""
``rangereg odometry INPUT``: the node's pipeline, offline, over a bag or a folder of scans.

The configuration is built exactly as the ``scan_aligner`` node builds it from its parameters
(preset, then ``--set`` overrides with the node's dotted names), and every scan goes through
the same :class:`rangereg_ros.odometry.ScanPipeline`, decoded by the same converters
(:mod:`rangereg_ros.odometry.offline`). With ``--crosscheck`` kiss-icp (Vizzo et al., RA-L
2023) runs on the same decoded scans; its trajectory is written beside ours with the
per-scan deviation.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time

import numpy as np
from rangereg_ros.cli import parse_sets
from rangereg_ros.cli.evaluate import format_table
from rangereg_ros.core.geometry import invert
from rangereg_ros.eval.relations import (LOCAL_SPAN_S, local_and_all, read_relations,
                                         relation_errors)
from rangereg_ros.eval.trajectory import deviation, evaluate, read_trajectory, write_trajectory
from rangereg_ros.odometry.config import LASER_PRESET, NODE_DEFAULT_PRESET
from rangereg_ros.odometry.offline import MapCollector, odometry_run, OdometryRun


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'odometry', help="run the node's odometry pipeline offline over a bag or scan folder",
        description="Run the scan_aligner node's pipeline (same code, same parameters) over "
        'a rosbag2 / ROS 1 bag (PointCloud2 or LaserScan) or a folder of scans (PLY, PCD, '
        'KITTI .bin, XYZ), as fast as it goes, and write the trajectory.')
    p.add_argument('input', metavar='INPUT', help='bag (rosbag2 folder or .bag) or scan folder')
    p.add_argument('--topic', help='scan topic in the bag (default: the only scan topic)')
    p.add_argument('--config', default=None, metavar='PRESET_OR_YAML',
                   help='preset name or YAML file, as the node\'s preset parameter '
                   f'(default: {NODE_DEFAULT_PRESET} for point clouds, {LASER_PRESET} for '
                   '2-D laser scans, as the node)')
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
    p.add_argument('--no-wheel-odometry', action='store_true',
                   help='ignore the wheel odometry a CARMEN log carries (by default it '
                   'predicts each scan, as the node\'s initial_guess.topic does)')
    p.add_argument('--plot', metavar='FILE.png',
                   help='top view of the trajectory (and kiss-icp\'s, the ground truth\'s and '
                   'the wheel odometry\'s when present) over the aligned scans')
    p.add_argument('--limit', type=int, default=0, help='process at most N scans')
    p.add_argument('--relations', metavar='FILE', default=None,
                   help='score the run against a SLAM-benchmark relations file (Kuemmerle et '
                   'al. 2009; by the stamps as the log wrote them), with the wheel odometry '
                   'over the same relations when the input has it')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


def _warn(msg: str) -> None:
    sys.stderr.write(f'\nrangereg odometry: warning: {msg}\n')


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
    if args.limit < 0:
        raise ValueError(f'--limit must be >= 0, got {args.limit}')
    bar = None if args.quiet else progress_bar()
    collect = MapCollector() if args.plot else None
    degenerate = []
    relations = read_relations(args.relations) if args.relations else None
    log_stamps, wheel = [], []

    def on_scan(scan, res) -> None:
        degenerate.append(max((d[3] for d in res.degenerate_directions), default=0.0))
        if collect is not None:
            collect(scan, res)
        log_stamps.append(scan.stamp_s if scan.log_stamp_s is None else scan.log_stamp_s)
        wheel.append(scan.odom)
    odo = odometry_run(args.input, args.config, parse_sets(args.set), args.topic,
                       args.scan_rate, args.limit, not args.no_wheel_odometry,
                       args.crosscheck, args.gt, stamped=args.format == 'tum', progress=bar,
                       on_skip=_warn, on_scan=on_scan)
    result, total = odo.run, odo.total
    if bar is not None:
        bar(result.total_input, total, result, final=True)
    if odo.error:
        raise ValueError(odo.error)
    out = Path(args.out or f'odometry.{args.format}')
    stamps = np.array(result.stamps)
    poses = np.array(result.poses)
    write_trajectory(out, stamps, poses, args.format)
    n_ok = len(result.poses)
    print(f'{n_ok} of {result.total_input} scans aligned ({len(result.skipped)} skipped), '
          f'{result.ms_per_scan:.1f} ms/scan; trajectory {out}')
    print(f'{sum(d > 0 for d in degenerate)} of {n_ok} scans degenerate '
          f'({sum(d >= 0.5 for d in degenerate)} with at least half of the motion along the '
          'weak direction from the motion prior; degeneracy.threshold)')
    kiss_path = None
    if args.crosscheck:
        kp = np.array(result.kiss_poses).reshape(-1, 4, 4)
        kstamps = np.array(result.kiss_stamps)
        kiss_path = sibling(out, 'kiss_icp', out.suffix)
        write_trajectory(kiss_path, kstamps, kp, args.format)
        # per-scan deviation on the scans both aligned, paired by scan (their stamps differ
        # for deskewed scans: ours is the sweep's middle)
        kidx = {k: i for i, k in enumerate(result.kiss_indices)}
        both = [(i, kidx[k]) for i, k in enumerate(result.indices) if k in kidx]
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
    if relations is not None:
        print(relations_summary(relations, log_stamps, poses, wheel, args.relations))
    gt = odo.ground_truth
    if args.plot:
        tracks = [('ours', poses)]
        if kiss_path is not None:
            tracks.append(('kiss-icp', np.array(result.kiss_poses).reshape(-1, 4, 4)))
        if collect.wheel:
            wheel = np.array(collect.wheel)
            tracks.append(('wheel odometry', np.einsum('ij,njk->nik',
                                                       poses[0] @ invert(wheel[0]), wheel)))
        if gt is not None:
            tracks.append(('ground truth', gt.poses))
        plot_map(args.plot, collect.cloud(), tracks, f'{Path(args.input).name}: {n_ok} scans')
        print(f'plot {args.plot}')
    if odo.evaluation_error:
        raise ValueError(odo.evaluation_error)
    if odo.evaluation is not None:
        print(format_table(odo.evaluation, 'ours vs ground truth'))
        if kiss_path is not None:
            print(format_table(evaluate(read_trajectory(kiss_path, args.format), gt),
                               'kiss-icp vs ground truth'))
    return 0


def relations_summary(relations, stamps, poses, wheel, name: str) -> str:
    """Lines scoring ``poses`` (and the wheels, where every scan had them) on ``relations``."""
    local, every = local_and_all(stamps, poses, relations)
    lines = [f'relations {Path(name).name}: {int(local.found.sum())} of {len(relations)} '
             f'have both scans; local (span <= {LOCAL_SPAN_S:g} s) {local.line()}; '
             f'all {every.line()}']
    if wheel and all(w is not None for w in wheel):
        w = relation_errors(stamps, np.array(wheel), relations)
        lines.append(f'  wheel odometry, local: {w.line()}')
    return '\n'.join(lines)


def plot_map(path: str, cloud: np.ndarray, tracks, title: str) -> None:
    """Top view (x, y in the odom frame) of the aligned scans and the trajectories."""
    import matplotlib   # optional and slow to import: only for --plot
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 9))
    if cloud.shape[0]:
        ax.scatter(cloud[:, 0], cloud[:, 1], s=0.2, c='0.25', lw=0, alpha=0.5,
                   rasterized=True, label='aligned scans')
    for (name, T), color in zip(tracks, ('tab:red', 'tab:blue', 'tab:orange', 'tab:green')):
        ax.plot(T[:, 0, 3], T[:, 1, 3], '-', color=color, lw=1.0, label=name)
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_title(title)
    ax.legend(loc='best', markerscale=20)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
