"""``rangereg motion BEFORE AFTER | S0 S1 S2 ... | FOLDER``: nonrigid motion (RBF field)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
from typing import Any, Dict, Optional

import numpy as np
from rangereg_ros.cli import CliError, parse_sets
from rangereg_ros.core.config import read_yaml_config
from rangereg_ros.core.io import read_cloud, write_ply
from rangereg_ros.core.nonrigid import MotionConfig, NonrigidMotion
from rangereg_ros.core.nonrigid_sequence import analyze_sequence
from rangereg_ros.core.types import ConfigError


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        'motion', help='nonrigid motion field from BEFORE to AFTER surface',
        description='Estimate one Gaussian-RBF motion field taking the BEFORE surface onto '
        'the AFTER surface (Laskov & Kambhamettu 2003): per-point displacement, modulus of '
        'dilation, divergence and residuals. The surfaces may be sampled independently.')
    p.add_argument('surfaces', nargs='+', metavar='SURFACE',
                   help='BEFORE AFTER (PLY, PCD, XYZ/CSV/TXT, ...; surfaces or 2-D curves, two '
                   'columns: the field is then 2-D), or three or more surfaces in order (a '
                   'sequence), or one folder of them (sorted by name; files named tracks.* '
                   'are skipped)')
    p.add_argument('--sequence', action='store_true',
                   help='treat two surfaces as a sequence (tracks, per-frame outputs)')
    p.add_argument('--tracks', metavar='FILE',
                   help='sequence: ground-truth tracks, text rows "frame tag x y z" (or "frame '
                   'tag x y" for curves) or .npy of shape (F, T, D): per-frame errors')
    p.add_argument('--track-points', metavar='FILE|N',
                   help='sequence: points of the first surface to track (text, D columns) or '
                   'a count of spread-out samples (default: the first frame of --tracks, else '
                   '20)')
    p.add_argument('--config', metavar='YAML', default=None,
                   help='YAML with motion parameters (top level, a "motion:" section or '
                   'ros__parameters)')
    p.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                   help='override a motion parameter, e.g. method=small_deformation or '
                   'motion.sigma=0.02')
    p.add_argument('--out', metavar='FILE',
                   help='write the before-surface with dx, dy, dz, magnitude, dilation, '
                   'divergence, residual, normal_residual (.ply or .npz; a sequence: .npz '
                   'with tracks, errors and per-frame dilation and divergence)')
    p.add_argument('--json', action='store_true', help='print one JSON summary')
    p.add_argument('--correspondence', metavar='FILE|rows',
                   help='ground-truth pairs (text, two integer columns: before row, after row) '
                   'or "rows" (row i <-> row i) to report correspondence errors')
    p.add_argument('--plot', metavar='FILE.png', help='render the displacement field (a '
                   'sequence: tracks, per-frame errors, dilation and divergence)')
    p.add_argument('--interpolate', metavar='K', type=int, default=0,
                   help='write K intermediate surfaces between before and after (needs --out; '
                   'files <out>_01 ... <out>_K)')
    p.add_argument('--quiet', action='store_true', help='no progress on stderr')
    return p


def _load_config(args) -> MotionConfig:
    cfg = MotionConfig()
    if args.config:
        data = read_yaml_config(Path(args.config))
        if 'motion' in data:
            if not isinstance(data['motion'], dict):
                raise ConfigError(f'{args.config}: "motion" must be a mapping')
            data = data['motion']
        cfg = cfg.with_overrides(data)
    return cfg.with_overrides(parse_sets(args.set))


def _ground_truth(spec: str, nb: int, na: int) -> np.ndarray:
    if spec == 'rows':
        if nb != na:
            raise CliError(f'--correspondence rows needs surfaces of equal size, got {nb} and '
                           f'{na} points')
        return np.repeat(np.arange(nb)[:, None], 2, axis=1)
    path = Path(spec)
    if not path.is_file():
        raise CliError(f'--correspondence: {spec} is neither "rows" nor an existing file')
    try:
        pairs = np.loadtxt(path, ndmin=2, comments='#', delimiter=None)
    except ValueError as err:
        raise CliError(f'--correspondence {spec}: not two integer columns ({err})') from None
    if pairs.shape[1] != 2 or pairs.shape[0] == 0 or np.any(pairs != np.round(pairs)):
        raise CliError(f'--correspondence {spec}: expected two integer columns (before row, '
                       f'after row), got shape {pairs.shape}')
    pairs = pairs.astype(np.intp)
    if pairs.min() < 0 or pairs[:, 0].max() >= nb or pairs[:, 1].max() >= na:
        raise CliError(f'--correspondence {spec}: index out of range (before has {nb} points, '
                       f'after {na})')
    return pairs


def _write(path: str, result, points: Optional[np.ndarray] = None) -> None:
    ext = Path(path).suffix.lower()
    f = result.fields()
    extra = {k: np.asarray(v) for k, v in f.items() if k not in ('x', 'y', 'z')}
    extra['residual'] = result.residual
    extra['normal_residual'] = result.normal_residual
    pts = result.points if points is None else points
    if ext == '.ply':
        write_ply(path, _pad3(pts), fields=extra)
    elif ext == '.npz':
        np.savez_compressed(
            path, points=pts, displacement=result.displacement, matched=result.matched,
            matched_index=result.matched_index, normals=result.normals, r1=result.r1,
            r2=result.r2, k1=result.k1, k2=result.k2, T_after_before=result.T_after_before,
            summary=json.dumps(result.summary()), **extra)
    else:
        raise CliError(f'--out {path}: unknown extension {ext or "(none)"!r}; use .ply or .npz')


def _plot(path: str, result) -> None:
    import matplotlib   # optional and slow to import: only for --plot
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    p, d = result.points, result.displacement
    mag = result.magnitude
    step = max(1, p.shape[0] // 1500)
    if p.shape[1] == 2:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 5))
        ax.plot(p[:, 0], p[:, 1], '.', color='0.6', ms=3, label='before')
        ax.plot(*result.moved.T, '.', color='C1', ms=3, label='moved')
        ax.quiver(p[::step, 0], p[::step, 1], d[::step, 0], d[::step, 1], mag[::step],
                  angles='xy', scale_units='xy', scale=1.0, width=0.003)
        ax.set_title('displacement')
        ax.set_aspect('equal')
        ax.legend()
        sc2 = ax2.scatter(p[:, 0], p[:, 1], c=result.dilation, s=12, cmap='coolwarm')
        ax2.set_title('modulus of dilation (length ratio)')
        ax2.set_aspect('equal')
        fig.colorbar(sc2, ax=ax2, shrink=0.7)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1, projection='3d')
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=mag, s=2, cmap='viridis')
    q = slice(None, None, step)
    ax.quiver(p[q, 0], p[q, 1], p[q, 2], d[q, 0], d[q, 1], d[q, 2], color='k',
              linewidth=0.5, arrow_length_ratio=0.2)
    ax.set_title('displacement [m]')
    fig.colorbar(sc, ax=ax, shrink=0.7)
    ax2 = fig.add_subplot(1, 2, 2, projection='3d')
    sc2 = ax2.scatter(p[:, 0], p[:, 1], p[:, 2], c=result.dilation, s=2, cmap='coolwarm')
    ax2.set_title('modulus of dilation')
    fig.colorbar(sc2, ax=ax2, shrink=0.7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _surface(path: str) -> np.ndarray:
    """Read a surface (N x 3) or a 2-D curve (N x 2: the field is then 2-D)."""
    cloud = read_cloud(path)
    return cloud.points[:, :2] if cloud.dim == 2 else cloud.points


def _pad3(p: np.ndarray) -> np.ndarray:
    """Return 3-D points for files: a curve's points get z = 0."""
    return p if p.shape[1] == 3 else np.c_[p, np.zeros(p.shape[0])]


def run(args) -> int:
    cfg = _load_config(args)
    if args.interpolate < 0:
        raise CliError(f'--interpolate must be >= 0, got {args.interpolate}')
    if args.interpolate and not args.out:
        raise CliError('--interpolate needs --out FILE to name the intermediate surfaces')
    if args.out and Path(args.out).suffix.lower() not in ('.ply', '.npz'):
        raise CliError(f'--out {args.out}: unknown extension; use .ply or .npz')
    paths = _surface_paths(args.surfaces, args.tracks)
    if len(paths) > 2 or args.sequence:
        return run_sequence(args, cfg, paths)
    if args.tracks or args.track_points:
        raise CliError('--tracks and --track-points need a sequence (three or more surfaces, '
                       'a folder, or --sequence)')
    args.before, args.after = paths
    before, after = _surface(args.before), _surface(args.after)
    if before.shape[1] != after.shape[1]:
        raise CliError(f'{args.before} is {before.shape[1]}-D and {args.after} is '
                       f'{after.shape[1]}-D: give two surfaces or two curves')
    pairs = (_ground_truth(args.correspondence, before.shape[0], after.shape[0])
             if args.correspondence else None)

    def progress(info: Dict[str, Any]) -> None:
        it, n = info['iteration'], info['iterations']
        if it == 1 or it % 5 == 0 or it == n:
            print(f'motion: iteration {it}/{n} rms={info["rms"]:.6g} moved={info["moved"]:.3g} '
                  f'({info["elapsed_s"]:.1f} s)', file=sys.stderr, flush=True)

    est = NonrigidMotion(cfg, callback=None if args.quiet else progress)
    result = est.fit(before, after).result_
    summary = result.summary()
    if pairs is not None:
        size = float(np.linalg.norm(before.max(axis=0) - before.min(axis=0)))
        err = np.linalg.norm(result.moved[pairs[:, 0]] - after[pairs[:, 1]], axis=1)
        summary['correspondence'] = {
            'pairs': int(pairs.shape[0]), 'mean_error': float(err.mean()),
            'max_error': float(err.max()), 'rms_error': float(np.sqrt(np.mean(err ** 2))),
            'mean_error_fraction': float(err.mean() / size) if size > 0 else float('nan'),
            'surface_size': size}
    if args.out:
        _write(args.out, result)
        written = [args.out]
        if args.interpolate:
            out = Path(args.out)
            k = args.interpolate
            for i in range(1, k + 1):
                name = out.with_name(f'{out.stem}_{i:02d}{out.suffix}')
                frac = i / (k + 1)
                _write_interp(name, result, frac)
                written.append(str(name))
        summary['written'] = written
    if args.plot:
        _plot(args.plot, result)
        summary['plot'] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        print(f'points {summary["points"]}  method {summary["method"]}  iterations '
              f'{summary["iterations"]}  time {summary["time_s"]:.2f} s')
        print(f'displacement mean {summary["mean_displacement"]:.6g}  max '
              f'{summary["max_displacement"]:.6g}  residual rms {summary["residual_rms"]:.6g}')
        print(f'dilation {summary["dilation_min"]:.4f} .. {summary["dilation_max"]:.4f}')
        if 'correspondence' in summary:
            c = summary['correspondence']
            print(f'correspondence error mean {c["mean_error"]:.6g}  max {c["max_error"]:.6g} '
                  f'({100 * c["mean_error_fraction"]:.3f} % of size)')
    return 0


def _write_interp(path: Path, result, frac: float) -> None:
    """Surface ``x + frac * v(x)`` along the recovered correspondence, with the fields."""
    _write(str(path), result, points=result.points + frac * result.displacement)


# --------------------------------------------------------------------------- sequences
_SURFACE_EXT = ('.ply', '.pcd', '.xyz', '.txt', '.csv', '.pts', '.npy', '.las', '.bin')


def _surface_paths(items, tracks: Optional[str]) -> list:
    """Expand the positional arguments: files as given, a single folder to its sorted files."""
    if len(items) == 1:
        d = Path(items[0])
        if not d.is_dir():
            raise CliError(f'{items[0]}: give BEFORE AFTER, three or more surfaces, or a '
                           'folder of surfaces')
        skip = Path(tracks).resolve() if tracks else None
        files = sorted(f for f in d.iterdir() if f.is_file()
                       and f.suffix.lower() in _SURFACE_EXT
                       and not f.name.lower().startswith('tracks')
                       and f.resolve() != skip)
        if len(files) < 2:
            raise CliError(f'{items[0]}: found {len(files)} surface files; a sequence needs '
                           'at least 2')
        return [str(f) for f in files]
    return list(items)


def _read_tracks(spec: str, frames: int, dim: int) -> np.ndarray:
    """Ground-truth tracks (F, T, D) from .npy or text rows ``frame tag coords``."""
    path = Path(spec)
    if not path.is_file():
        raise CliError(f'--tracks: {spec} is not a file')
    try:
        if path.suffix.lower() == '.npy':
            gt = np.load(path)
        else:
            rows = np.loadtxt(path, ndmin=2, comments='#')
            if rows.shape[1] != 2 + dim:
                raise CliError(f'--tracks {spec}: expected {2 + dim} columns (frame tag '
                               f'{"x y z" if dim == 3 else "x y"}), got {rows.shape[1]}')
            f, t = rows[:, 0].astype(int), rows[:, 1].astype(int)
            if f.min() < 0 or t.min() < 0:
                raise CliError(f'--tracks {spec}: negative frame or tag index')
            gt = np.full((f.max() + 1, t.max() + 1, dim), np.nan)
            gt[f, t] = rows[:, 2:]
    except ValueError as err:
        raise CliError(f'--tracks {spec}: not readable ({err})') from None
    if gt.ndim != 3 or gt.shape[0] != frames or gt.shape[2] != dim:
        raise CliError(f'--tracks {spec}: expected tracks for {frames} frames of {dim}-D '
                       f'points, got shape {gt.shape}')
    if not np.all(np.isfinite(gt)):
        raise CliError(f'--tracks {spec}: some (frame, tag) rows are missing')
    return gt


def _track_points(spec: Optional[str], dim: int):
    """Points to track: a file of D columns, a count, or None (the default)."""
    if spec is None:
        return None, 20
    if spec.isdigit():
        if int(spec) < 1:
            raise CliError('--track-points must be a file or a count >= 1')
        return None, int(spec)
    path = Path(spec)
    if not path.is_file():
        raise CliError(f'--track-points: {spec} is neither a count nor an existing file')
    pts = np.loadtxt(path, ndmin=2, comments='#')
    if pts.shape[1] != dim:
        raise CliError(f'--track-points {spec}: expected {dim} columns, got {pts.shape[1]}')
    return pts, pts.shape[0]


def run_sequence(args, cfg: MotionConfig, paths) -> int:
    """Per-pair fields through the sequence and tracks by the composed fields."""
    if args.correspondence or args.interpolate:
        raise CliError('--correspondence and --interpolate apply to one pair, not a sequence '
                       '(use --tracks)')
    if args.out and Path(args.out).suffix.lower() != '.npz':
        raise CliError(f'--out {args.out}: a sequence is written as .npz')
    frames = [_surface(p) for p in paths]
    dims = {f.shape[1] for f in frames}
    if len(dims) > 1:
        raise CliError('the sequence mixes 2-D curves and 3-D surfaces')
    dim = dims.pop()
    gt = _read_tracks(args.tracks, len(frames), dim) if args.tracks else None
    pts, count = _track_points(args.track_points, dim)
    if pts is not None and gt is not None and pts.shape[0] != gt.shape[1]:
        raise CliError(f'--track-points has {pts.shape[0]} points but --tracks has '
                       f'{gt.shape[1]} tracks')

    def progress(info: Dict[str, Any]) -> None:
        print(f'motion: pair {info["pair"]}/{info["pairs"]} ({info["elapsed_s"]:.1f} s)',
              file=sys.stderr, flush=True)

    res = analyze_sequence(frames, cfg, track_points=pts, ground_truth=gt, num_tracks=count,
                           callback=None if args.quiet else progress)
    summary = res.summary()
    summary['files'] = [str(p) for p in paths]
    if gt is not None:
        summary['frame_errors_no_motion'] = [
            float(v) for v in np.linalg.norm(gt - gt[0], axis=2).mean(axis=1)]
    if args.out:
        extra = {}
        for k, r in enumerate(res.pairs):
            extra[f'pair{k:02d}_points'] = r.points
            extra[f'pair{k:02d}_displacement'] = r.displacement
            extra[f'pair{k:02d}_dilation'] = r.dilation
            extra[f'pair{k:02d}_divergence'] = r.divergence
        np.savez_compressed(args.out, tracks=res.tracks, track_dilation=res.track_dilation,
                            track_divergence=res.track_divergence,
                            track_dilation_total=res.track_dilation_total,
                            errors=res.errors if res.errors is not None else np.zeros(0),
                            summary=json.dumps(summary), **extra)
        summary['written'] = [args.out]
    if args.plot:
        _plot_sequence(args.plot, res, gt)
        summary['plot'] = args.plot
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f'frames {len(frames)}  tracks {res.tracks.shape[1]}  time {res.time_s:.2f} s')
    print('frame  dilation(median, to frame 0)  divergence(median)' +
          ('  error mean  no-motion' if gt is not None else ''))
    for k in range(len(frames)):
        line = (f'{k:5d}  {np.median(res.track_dilation_total[k]):28.4f}  '
                + (f'{np.median(res.track_divergence[k - 1]):18.4f}' if k else f'{"":>18}'))
        if gt is not None:
            line += (f'  {summary["frame_errors"][k]:10.6g}  '
                     f'{summary["frame_errors_no_motion"][k]:9.6g}')
        print(line)
    return 0


def _plot_sequence(path: str, res, gt) -> None:
    import matplotlib   # optional and slow to import: only for --plot
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    tr = res.tracks
    F = tr.shape[0]
    fig = plt.figure(figsize=(13, 9))
    three = tr.shape[2] == 3
    ax = fig.add_subplot(2, 2, 1, projection='3d' if three else None)
    f0 = res.pairs[0].points[::max(1, res.pairs[0].points.shape[0] // 1500)]
    ax.scatter(*f0.T, s=1, color='0.75')
    for j in range(tr.shape[1]):
        ax.plot(*tr[:, j].T, '-', color='C0', lw=1, label='tracked' if j == 0 else None)
        if gt is not None:
            ax.plot(*gt[:, j].T, '--', color='C3', lw=1,
                    label='ground truth' if j == 0 else None)
    ax.set_title('tracks (composed pair fields) over frame 0')
    ax.legend(loc='upper left')
    ax2 = fig.add_subplot(2, 2, 2)
    if res.errors is not None:
        ax2.plot(range(F), res.frame_errors, 'o-', label='tracked')
        ax2.plot(range(F), np.linalg.norm(gt - gt[0], axis=2).mean(axis=1), 's--',
                 label='no motion')
        ax2.set_ylabel('mean track error [m]')
        ax2.legend()
    else:
        ax2.text(0.5, 0.5, 'no ground-truth tracks', ha='center', transform=ax2.transAxes)
    ax2.set_xlabel('frame')
    ax2.grid(True, alpha=0.3)
    ax3 = fig.add_subplot(2, 2, 3)
    tot = res.track_dilation_total
    ax3.plot(range(F), np.median(tot, axis=1), 'o-', color='C2')
    ax3.fill_between(range(F), np.percentile(tot, 10, axis=1), np.percentile(tot, 90, axis=1),
                     color='C2', alpha=0.2)
    ax3.set_title('modulus of dilation along the tracks (to frame 0; median, 10-90 %)')
    ax3.set_xlabel('frame')
    ax3.grid(True, alpha=0.3)
    ax4 = fig.add_subplot(2, 2, 4)
    dv = res.track_divergence
    ax4.boxplot([dv[k] for k in range(dv.shape[0])], positions=np.arange(1, F))
    ax4.axhline(0.0, color='k', lw=0.5)
    ax4.set_title('divergence of each pair field at the tracks (frame k-1 -> k)')
    ax4.set_xlabel('frame')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
