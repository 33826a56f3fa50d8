"""Benchmark: nonrigid surface motion, full vs small-deformation vs deformable CPD (pycpd).

Cases (Laskov & Kambhamettu, PAMI 2003, sec. 6 style experiments):
  (a) paper bending: a 2 m x 1 m sheet rolled isometrically by five total bend angles;
  (b) face: the face scan ``face-x.txt`` deformed by a synthetic smile and an opening mouth,
      five magnitudes each;
  (c) real nonrigid pairs ``face-x/face-y`` and ``bunny-x/bunny-y`` (row i <-> row i),
      rigidly pre-aligned once by the core ICP (robust preset, from the centroid offset),
      the same input for every method;
  (d) curve: the 2-D fish pair ``fish_source/fish_target`` (91 x 2, row i <-> row i);
  (e) sequence: the simulated tongue-like blob bending and stretching over 12 frames
      (rangereg_ros.sim.deforming), tracks by the composed pair fields vs the tags.
In cases (a)-(c) the before- and after-surfaces are sampled independently (disjoint random
subsets or independent samples); the fish is the same 91 samples, moved. The error of a
before point is ``|x + v(x) - gt(x)|``.
All methods run in this process on the same data with one BLAS thread each. ``none`` is
the error of no motion at all (the before points themselves), a reference floor-or-ceiling:
on the face cases most of the surface does not move.

Run:  .venv-bench/bin/python bench/nonrigid.py [--quick] [--points N] [--png FILE]
      [--cases bending,smile,open_mouth,real,curve,sequence[,scaling]]
      [--methods full,small_def,pycpd,none]
      [--set KEY=VALUE ...] (motion parameters of our two methods)
(``make bench-venv`` installs the pycpd peer.)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('MKL_NUM_THREADS', '1')

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common import DATA as SHARED_DATA  # noqa: E402
from rangereg_ros.cli import CliError, parse_sets  # noqa: E402
from rangereg_ros.core.config import load_config  # noqa: E402
from rangereg_ros.core.icp import register  # noqa: E402
from rangereg_ros.core.nonrigid import NonrigidMotion  # noqa: E402
from rangereg_ros.sim.face import mouth_depth, open_mouth, smile  # noqa: E402

DATA = SHARED_DATA / 'cpd_nonrigid_probreg'


# --------------------------------------------------------------------------- deformations
def bend(p, angle):
    """Roll the sheet (x in [-1, 1]) isometrically about an axis parallel to y."""
    if angle == 0:
        return p.copy()
    R = 2.0 / angle
    th = p[:, 0] / R
    return np.c_[R * np.sin(th), p[:, 1], R * (1 - np.cos(th)) + p[:, 2]]


def sheet(rng, n):
    return np.c_[rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n), np.zeros(n)]


# Face frame of face-x.txt (mm): +x runs down the face, y across it, -z towards the camera.
# --------------------------------------------------------------------------- methods
# Every case uses the defaults, including the isometric dilation prior (paper bends without
# stretching; skin nearly so). The synthetic bunny deformation stretches: there
# ``--bunny-no-prior`` adds a row with both priors against stretching off: the isometric
# dilation prior (dilation_weight=0) and the penalty on tangential sliding of the finer
# levels (tangential_weight=0), since a stretching surface does slide along itself.
OVERRIDES = {}


def run_ours(method):
    def fit(before, after, **options):
        return NonrigidMotion(method=method, **{**OVERRIDES, **options}).fit(
            before, after).result_.moved
    return fit


def run_cpd(before, after, **_):
    from pycpd import DeformableRegistration  # optional peer, only for the pycpd rows
    mu = before.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((before - mu) ** 2, axis=1))))
    reg = DeformableRegistration(X=(after - mu) / s, Y=(before - mu) / s, alpha=2.0, beta=2.0)
    ty, _ = reg.register()
    return ty * s + mu


def run_none(before, after, **_):
    return before.copy()


METHODS = [('full', run_ours('full')), ('small_def', run_ours('small_deformation')),
           ('pycpd', run_cpd), ('none', run_none)]


def measure(fn, before, after, gt, options):
    tracemalloc.start()
    t0 = time.perf_counter()
    moved = fn(before, after, **options)
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    e = np.linalg.norm(moved - gt, axis=1)
    return float(e.mean()), float(e.max()), dt, peak / 2 ** 20


# --------------------------------------------------------------------------- cases
def cases(args):
    rng = np.random.default_rng(args.seed)
    n = args.points
    angles = [30, 60, 90, 135, 180] if not args.quick else [60, 180]
    for deg in angles:
        b = sheet(rng, n)
        a = bend(sheet(rng, n), np.radians(deg))
        yield 'bending', f'{deg} deg', b, a, bend(b, np.radians(deg))
    face = np.loadtxt(DATA / 'face-x.txt')
    zm = mouth_depth(face)
    perm = rng.permutation(face.shape[0])
    fb, fa = face[perm[:n]], face[perm[n:2 * n]]
    for s in ([2, 4, 6, 8, 10] if not args.quick else [4, 10]):
        yield 'smile', f'{s} mm', fb, smile(fa, s, zm), smile(fb, s, zm)
    for deg in ([3, 6, 9, 12, 15] if not args.quick else [6, 15]):
        yield 'open_mouth', f'{deg} deg', fb, open_mouth(fa, deg, zm), open_mouth(fb, deg, zm)
    for name in ('face', 'bunny'):
        x = np.loadtxt(DATA / f'{name}-x.txt')
        y = np.loadtxt(DATA / f'{name}-y.txt')
        perm = rng.permutation(x.shape[0])
        m = min(n, x.shape[0] // 2)
        ib, ia = perm[:m], perm[m:2 * m]
        b, a = x[ib], y[ia]
        t0 = time.perf_counter()
        # The deformation is large (the bunny's no-motion error is a third of its size):
        # start from the centroid offset and use the robust (M-estimator) preset, which the
        # deformed parts do not drag as far as least squares does.
        init = np.eye(4)
        init[:3, 3] = a.mean(axis=0) - b.mean(axis=0)
        T = register(b, a, config=load_config('robust'),
                     init_T_target_source=init).T_target_source
        print(f'# {name}: rigid pre-alignment by the core ICP {time.perf_counter() - t0:.2f} s',
              flush=True)
        yield 'real', f'{name} x->y', b @ T[:3, :3].T + T[:3, 3], a, y[ib]
    # (d) the 2-D fish curve pair (91 points, row i <-> row i, the same samples moved):
    # the field is 2-D, each point's frame its tangent and normal.
    yield 'curve', 'fish 2-D', np.loadtxt(DATA / 'fish_source.txt'), \
        np.loadtxt(DATA / 'fish_target.txt'), np.loadtxt(DATA / 'fish_target.txt')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--points', type=int, default=2000, help='points per surface')
    ap.add_argument('--quick', action='store_true', help='two magnitudes per case')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--png', default=str(REPO / 'bench' / 'nonrigid_error_curves.png'))
    ap.add_argument('--bunny-no-prior', action='store_true',
                    help='also run the full method on the bunny with dilation_weight=0 and '
                    'tangential_weight=0')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='motion parameter for full and small_def (repeatable)')
    ap.add_argument('--labels', default='',
                    help='comma-separated substrings: only cases whose label has one')
    ap.add_argument('--cases', default='bending,smile,open_mouth,real,curve,sequence',
                    help='comma-separated subset of the cases')
    ap.add_argument('--methods', default='full,small_def,pycpd,none')
    ap.add_argument('--scaling-points', type=int, default=50000,
                    help='points per surface of the case "scaling" (not run by default)')
    ap.add_argument('--sequence-points', type=int, default=1500,
                    help='points per frame of the simulated sequence (case "sequence")')
    args = ap.parse_args(argv)
    use = [m for m in METHODS if m[0] in args.methods.split(',')]
    try:
        OVERRIDES.update(parse_sets(args.set))
    except CliError as err:
        raise SystemExit(str(err))
    rows = []
    hdr = (f'{"case":<11} {"deformation":<12} {"gt max":>8} {"method":<10} {"mean err":>9} '
           f'{"max err":>9} {"mean/size":>9} {"max/size":>9} {"time s":>7} {"peak MiB":>8}')
    print(hdr)
    print('-' * len(hdr))
    for case, label, before, after, gt in cases(args):
        if case not in args.cases.split(',') or (
                args.labels and not any(t in label for t in args.labels.split(','))):
            continue
        size = float(np.linalg.norm(before.max(axis=0) - before.min(axis=0)))
        gt_max = float(np.linalg.norm(gt - before, axis=1).max())
        for name, fn in use:
            mean, mx, dt, mem = measure(fn, before, after, gt, {})
            rows.append((case, label, gt_max, name, mean, mx, size, dt, mem))
            print(f'{case:<11} {label:<12} {gt_max:8.3f} {name:<10} {mean:9.4f} {mx:9.4f} '
                  f'{mean / size:9.5f} {mx / size:9.5f} {dt:7.1f} {mem:8.0f}', flush=True)
        if args.bunny_no_prior and label.startswith('bunny'):
            mean, mx, dt, mem = measure(run_ours('full'), before, after, gt,
                                        {'dilation_weight': 0.0, 'tangential_weight': 0.0})
            print(f'{case:<11} {label:<12} {gt_max:8.3f} {"full nopri":<10} {mean:9.4f} '
                  f'{mx:9.4f} {mean / size:9.5f} {mx / size:9.5f} {dt:7.1f} {mem:8.0f}',
                  flush=True)
    print('sizes: bending sheet diagonal 2.236 m; face bbox diagonal in mm; '
          'errors in the data units')
    seq = run_sequence(args) if 'sequence' in args.cases.split(',') else None
    if 'scaling' in args.cases.split(','):
        run_scaling(args)
    _plot(rows, args.png, seq)
    print(f'curves: {args.png}')
    return 0


def run_sequence(args):
    """The simulated tongue-like blob (12 frames): per-frame track errors vs no motion."""
    from rangereg_ros.core.nonrigid_sequence import analyze_sequence
    from rangereg_ros.sim.deforming import deforming_sequence
    seq = deforming_sequence(frames=12, points=args.sequence_points, tags=20, seed=args.seed)
    t0 = time.perf_counter()
    res = analyze_sequence(seq.frames, dict(OVERRIDES), ground_truth=seq.tracks)
    dt = time.perf_counter() - t0
    none = np.linalg.norm(seq.tracks - seq.tracks[0], axis=2).mean(axis=1)
    print(f'# sequence: 12 frames x {args.sequence_points} points, 20 tags, '
          f'{dt:.1f} s for 11 pairs; errors in mm')
    print('frame ' + ' '.join(f'{k:6d}' for k in range(12)))
    print('full  ' + ' '.join(f'{1000 * v:6.2f}' for v in res.frame_errors))
    print('none  ' + ' '.join(f'{1000 * v:6.2f}' for v in none))
    print('dil   ' + ' '.join(f'{v:6.3f}' for v in np.median(res.track_dilation_total, 1)))
    return res, none


def run_scaling(args):
    """Time and peak memory of the full method at ``--scaling-points`` per surface."""
    rng = np.random.default_rng(args.seed)
    n = args.scaling_points
    for deg in (90, 180):
        b = sheet(rng, n)
        a = bend(sheet(rng, n), np.radians(deg))
        mean, mx, dt, mem = measure(run_ours('full'), b, a, bend(b, np.radians(deg)), {})
        print(f'scaling     {deg} deg x {n:<6d} full       {mean:9.4f} {mx:9.4f} '
              f'time {dt:.1f} s  peak {mem:.0f} MiB', flush=True)


def _plot(rows, path, seq=None):
    import matplotlib  # optional heavy dependency, only for the figure
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    cases_ = ['bending', 'smile', 'open_mouth']
    fig, axes = plt.subplots(1, 4 if seq else 3, figsize=(20 if seq else 15, 4.2))
    if seq:
        res, none = seq
        ax = axes[3]
        ax.plot(1000 * res.frame_errors, 'o-', label='full (composed pair fields)')
        ax.plot(1000 * none, 's--', label='none')
        ax.set_title('sequence: simulated tongue, 12 frames')
        ax.set_xlabel('frame')
        ax.set_ylabel('mean track error [mm]')
        ax.grid(True, alpha=0.3)
        ax.legend()
    for ax, case in zip(axes, cases_):
        for name in sorted({r[3] for r in rows}):
            pts = sorted((r[2] / r[6], r[4] / r[6]) for r in rows if r[0] == case and r[3] == name)
            if pts:
                ax.plot(*zip(*pts), marker='o', label=name)
        ax.set_title(case)
        ax.set_xlabel('max ground-truth displacement / surface size')
        ax.set_ylabel('mean correspondence error / surface size')
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == '__main__':
    sys.exit(main())
