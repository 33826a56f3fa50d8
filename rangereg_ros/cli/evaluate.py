"""
``rangereg evaluate EST GT``: ATE, RPE and KITTI drift of a trajectory against ground truth.

``rangereg evaluate EST --relations FILE``: the relation error of the Freiburg SLAM benchmark
(Kuemmerle et al. 2009; :mod:`rangereg_ros.eval.relations`), for logs that have relations
instead of a ground-truth trajectory.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from rangereg_ros.cli import CliError
from rangereg_ros.eval.relations import LOCAL_SPAN_S, local_and_all, read_relations
from rangereg_ros.eval.trajectory import Evaluation, evaluate, read_trajectory


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'evaluate', help='ATE, RPE and drift of an estimated trajectory vs ground truth',
        description='Compare an estimated trajectory with ground truth (TUM or KITTI files): '
        'ATE after SE(3) alignment and without, RPE per frame and per metre, KITTI drift; '
        'or with the relations of the Freiburg SLAM benchmark (--relations): the mean and '
        'standard deviation of the relative-motion error, local relations and all.')
    p.add_argument('est', metavar='EST', help='estimated trajectory (TUM or KITTI)')
    p.add_argument('gt', metavar='GT', nargs='?', default=None,
                   help='ground-truth trajectory (TUM or KITTI); optional with --relations')
    p.add_argument('--relations', metavar='FILE', default=None,
                   help='a relations file of the SLAM benchmark (t_i t_j x y z roll pitch '
                   'yaw per line); needs a stamped (TUM) estimate')
    p.add_argument('--max-span', type=float, default=LOCAL_SPAN_S,
                   help='relations whose stamps are at most this far apart are "local" [s] '
                   f'(default {LOCAL_SPAN_S:g})')
    p.add_argument('--format', choices=('tum', 'kitti'), default=None,
                   help='file format of both files (default: by column count)')
    p.add_argument('--max-diff', type=float, default=0.02,
                   help='maximum stamp difference for association [s] (default 0.02)')
    p.add_argument('--delta', type=float, default=1.0,
                   help='distance for the per-metre RPE [m] (default 1.0)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--plot', metavar='FILE.png', help='write a plot of both trajectories and '
                   'the error over time')
    return p


def format_table(ev: Evaluation, name: str = '') -> str:
    d = ev.drift
    lines = [
        f'{name or "estimate"}: {ev.num_matched} of {ev.num_estimate} poses matched '
        f'({ev.num_ground_truth} in ground truth), path {ev.length_m:.2f} m',
        f'  ATE aligned     rmse {ev.ate_aligned["rmse"]:.4f} m   mean '
        f'{ev.ate_aligned["mean"]:.4f}   max {ev.ate_aligned["max"]:.4f}',
        f'  ATE unaligned   rmse {ev.ate_unaligned["rmse"]:.4f} m   mean '
        f'{ev.ate_unaligned["mean"]:.4f}   max {ev.ate_unaligned["max"]:.4f}',
        f'  RPE per frame   rmse {ev.rpe_frame_translation["rmse"]:.4f} m   '
        f'{ev.rpe_frame_rotation_deg["rmse"]:.4f} deg',
        f'  RPE per {ev.rpe_delta_m:g} m    mean {ev.rpe_metre_translation_pct["mean"]:.3f} %   '
        f'{ev.rpe_metre_rotation_deg_per_m["mean"]:.4f} deg/m',
        f'  drift           {d["translation_pct"]:.3f} %   '
        f'{d["rotation_deg_per_100m"]:.3f} deg/100 m   ({d["segments"]} segments; '
        f'{d["note"]})',
    ]
    return '\n'.join(lines)


def plot(path: str, evaluations, labels) -> None:
    """Top view of the ground truth and the aligned estimates, and the error over time."""
    import matplotlib   # optional and slow to import: only for --plot
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5))
    gt = evaluations[0].gt
    ax0.plot(gt[:, 0, 3], gt[:, 1, 3], 'k-', lw=2, label='ground truth')
    for ev, lab in zip(evaluations, labels):
        p = ev.est_aligned
        ax0.plot(p[:, 0, 3], p[:, 1, 3], '-', lw=1, label=f'{lab} (aligned)')
        t = ev.stamps - ev.stamps[0]
        ax1.plot(t, ev.errors_aligned, '-', label=f'{lab} aligned')
        ax1.plot(t, ev.errors_unaligned, '--', label=f'{lab} unaligned')
    ax0.set_xlabel('x [m]')
    ax0.set_ylabel('y [m]')
    ax0.set_aspect('equal', adjustable='datalim')
    ax0.legend()
    ax0.set_title('trajectories (top view)')
    ax1.set_xlabel('time [s]')
    ax1.set_ylabel('position error [m]')
    ax1.set_title('absolute error over time')
    ax1.legend()
    ax1.grid(True, alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def relations_report(est, args) -> dict:
    """Score ``est`` against ``args.relations``: the local relations, and all of them."""
    if est.stamps is None:
        raise CliError(f'{args.est}: relations are found by stamp, and a KITTI file has none; '
                       'write the trajectory as TUM (--format tum)')
    rel = read_relations(args.relations)
    local, every = local_and_all(est.stamps, est.poses, rel, args.max_diff, args.max_span)
    return {'local': local, 'all': every, 'file': rel}


def plot_relations(path: str, report: dict, label: str) -> None:
    """Each relation's translation and rotation error against the time of its first scan."""
    import matplotlib   # optional and slow to import: only for --plot
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    rel, every, local = report['file'], report['all'], report['local']
    t0 = float(rel.stamps[:, 0].min())
    t = rel.stamps[every.used, 0] - t0
    is_local = local.used[every.used]
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for ax, err, unit in ((ax0, every.translation, 'm'), (ax1, every.rotation_deg, 'deg')):
        ax.semilogy(t[~is_local], np.maximum(err[~is_local], 1e-6), '.', ms=3, color='0.6',
                    label=f'loop relations (span > {local.max_span_s:g} s)')
        ax.semilogy(t[is_local], np.maximum(err[is_local], 1e-6), '.', ms=3, color='C0',
                    label='local relations')
        ax.set_ylabel(f'error [{unit}]')
        ax.grid(True, which='both', alpha=0.3)
    ax0.set_title(f'{label}: relation error (local {local.line()})')
    ax0.legend(loc='upper left')
    ax1.set_xlabel(f'time of the first scan [s after {t0:.3f}]')
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    est = read_trajectory(args.est, args.format)
    if args.gt is None and args.relations is None:
        raise CliError('give a ground-truth trajectory GT, or --relations FILE')
    rel = relations_report(est, args) if args.relations else None
    rel_json = None if rel is None else {'local': rel['local'].summary(),
                                         'all': rel['all'].summary()}
    if rel is not None and not args.json:
        loc = rel['local']
        print(f'{Path(args.est).name} against {Path(args.relations).name}: '
              f'{int(loc.found.sum())} of {loc.found.size} relations have both scans '
              f'(stamps within {args.max_diff:g} s)')
        print(f'  local (span <= {args.max_span:g} s)  {loc.line()}')
        print(f'  all relations       {rel["all"].line()}')
    if args.gt is None:                   # relations only
        if args.plot:
            plot_relations(args.plot, rel, Path(args.est).name)
        if args.json:
            print(json.dumps(_clean(rel_json)))
        elif args.plot:
            print(f'plot written to {args.plot}')
        return 0
    gt = read_trajectory(args.gt, args.format)
    ev = evaluate(est, gt, max_diff=args.max_diff, rpe_delta_m=args.delta)
    if args.plot:
        plot(args.plot, [ev], [Path(args.est).stem])
    if args.json:
        out = ev.to_dict()
        if rel_json is not None:
            out['relations'] = rel_json
        print(json.dumps(_clean(out)))
    else:
        print(format_table(ev, Path(args.est).name))
        if args.plot:
            print(f'plot written to {args.plot}')
    return 0
