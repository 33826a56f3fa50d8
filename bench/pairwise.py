"""
Pairwise registration benchmark on the Stanford bunny (issue 2).

Runs our presets and the peers (small_gicp, Open3D; from the benchmark venv, see
``make bench-venv``) on the same 23 scan pairs (overlap >= 30 % both ways) and the same
initial guesses: the true pose rotated by 5/10/20/30/45 degrees about a random axis
through the aligned source's centroid and shifted 5 or 20 mm. Success = within 1 degree
and 2 mm of the truth. Peers use 1 mm voxels and a 5 mm correspondence gate, as in the
issue's reference figures; ``ours:default`` runs with no options at all.

    .venv-bench/bin/python bench/pairwise.py [--trials 5] [--angles 5 10 20 30 45]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time
import zlib

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import bunny, bunny_pairs, errors, perturb, steady_allocator  # noqa: E402,E501
from rangereg_ros.core.config import load_config  # noqa: E402
from rangereg_ros.core.icp import Registration  # noqa: E402

VOXEL, GATE = 0.001, 0.005


def ours(preset, overrides=None):
    reg = Registration(load_config(preset, overrides or {}))

    def run(target, source, init):
        return reg.register(source, target, init).T_target_source
    return run


def small_gicp_method(kind):
    import small_gicp  # optional peer (make bench-venv); methods() skips it when missing

    def run(target, source, init):
        res = small_gicp.align(target, source, init_T_target_source=init,
                               registration_type=kind, downsampling_resolution=VOXEL,
                               max_correspondence_distance=GATE, num_threads=2)
        return res.T_target_source
    return run


def open3d_method(kind):
    import open3d as o3d  # optional peer (make bench-venv); methods() skips it when missing
    reg = o3d.pipelines.registration

    def run(target, source, init):
        t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)).voxel_down_sample(VOXEL)
        s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)).voxel_down_sample(VOXEL)
        crit = reg.ICPConvergenceCriteria(max_iteration=50)
        if kind == 'gicp':
            est = reg.TransformationEstimationForGeneralizedICP()
            r = reg.registration_generalized_icp(s, t, GATE, init, est, crit)
        elif kind == 'point_to_plane':
            t.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(15))
            r = reg.registration_icp(s, t, GATE, init,
                                     reg.TransformationEstimationPointToPlane(), crit)
        else:
            r = reg.registration_icp(s, t, GATE, init,
                                     reg.TransformationEstimationPointToPoint(), crit)
        return np.asarray(r.transformation)
    return run


def methods(selected):
    fixed = {'sampling.voxel.voxel_size': VOXEL, 'rejection.max_distance.max_distance': GATE}
    table = {
        'ours:default': lambda: ours('default'),
        'ours:generalized_icp': lambda: ours('generalized_icp', fixed),
        'ours:point_to_plane': lambda: ours('point_to_plane', fixed),
        'ours:symmetric': lambda: ours('symmetric', fixed),
        'ours:point_to_point': lambda: ours('point_to_point', fixed),
        'ours:robust': lambda: ours('robust'),
        'small_gicp:GICP': lambda: small_gicp_method('GICP'),
        'small_gicp:ICP': lambda: small_gicp_method('ICP'),
        'open3d:gicp': lambda: open3d_method('gicp'),
        'open3d:point_to_plane': lambda: open3d_method('point_to_plane'),
        'open3d:point_to_point': lambda: open3d_method('point_to_point'),
    }
    out = {}
    for name in selected:
        try:
            out[name] = table[name]()
        except ImportError as err:
            print(f'# {name}: skipped ({err}); run make bench-venv', file=sys.stderr)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--trials', type=int, default=5, help='seeded trials per cell')
    ap.add_argument('--angles', type=float, nargs='+', default=[5, 10, 20, 30, 45])
    ap.add_argument('--shifts', type=float, nargs='+', default=[0.005, 0.020])
    ap.add_argument('--methods', nargs='+', default=[
        'ours:default', 'ours:generalized_icp', 'ours:point_to_plane', 'ours:symmetric',
        'ours:point_to_point', 'small_gicp:GICP', 'open3d:gicp', 'open3d:point_to_plane'])
    ap.add_argument('--max-pairs', type=int, default=0, help='use only the first N pairs')
    args = ap.parse_args(argv)
    scans, poses = bunny()
    pairs = bunny_pairs(scans, poses)
    if args.max_pairs:
        pairs = pairs[:args.max_pairs]
    print(f'# {len(pairs)} bunny pairs with overlap >= 30 %; '
          f'{args.trials} trials x {len(args.shifts)} shifts per angle')
    ms = methods(args.methods)
    stats = {m: {a: [] for a in args.angles} for m in ms}
    for a_name, b_name, T_gt, _ in pairs:
        target, source = scans[a_name], scans[b_name]
        for angle in args.angles:
            for shift in args.shifts:
                for trial in range(args.trials):
                    seed = zlib.crc32(f"{a_name}{b_name}{angle}{shift}{trial}".encode())
                    init = perturb(T_gt, source, angle, shift, seed)
                    for name, fn in ms.items():
                        t0 = time.perf_counter()
                        try:
                            T = fn(target, source, init)
                        except Exception as err:  # a failed registration counts as a miss
                            print(f'# {name} {b_name}->{a_name}: {err}', file=sys.stderr)
                            T = init
                        dt = time.perf_counter() - t0
                        et, er = errors(T, T_gt)
                        stats[name][angle].append((et <= 0.002 and er <= 1.0, et, er, dt))
        print(f'# done {b_name} -> {a_name}', file=sys.stderr, flush=True)
    head = f'{"method":24s}' + ''.join(f'{int(a):>7d}deg' for a in args.angles)
    print('\nsuccess rate (within 1 deg and 2 mm)')
    print(head + '   median_err_mm  median_err_deg  median_ms')
    for name in ms:
        rows = [r for a in args.angles for r in stats[name][a]]
        ok = [r for r in rows if r[0]]
        line = f'{name:24s}' + ''.join(
            f'{np.mean([r[0] for r in stats[name][a]]):10.2f}' for a in args.angles)
        med_t = np.median([r[1] for r in ok]) * 1000 if ok else float('nan')
        med_r = np.median([r[2] for r in ok]) if ok else float('nan')
        line += f'   {med_t:13.3f}  {med_r:14.3f}  {np.median([r[3] for r in rows]) * 1000:9.1f}'
        print(line)
    return 0


if __name__ == '__main__':
    steady_allocator()          # peers run in this process: the same malloc for all
    sys.exit(main())
