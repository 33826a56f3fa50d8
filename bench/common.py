"""Shared benchmark helpers: the shared real data, initial-guess perturbations, errors."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
import sys
import warnings

import numpy as np
from rangereg_ros.core.geometry import invert, transform_error, transform_points
from rangereg_ros.core.io import read_points as rr_read
from rangereg_ros.eval.datasets import read_bun_conf
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
# the project's shared real data: $RANGEREG_DATA, else ../shared/data from the repo root
DATA = Path(os.environ.get('RANGEREG_DATA') or REPO.parent / 'shared' / 'data')
BUNNY = DATA / 'stanford_bunny_scans'
CACHE = REPO / 'bench' / '.cache'
BUNNY_SCANS = ['bun000', 'bun045', 'bun090', 'bun180', 'bun270', 'bun315', 'chin',
               'ear_back', 'top2', 'top3']


# glibc malloc settings of steady_allocator(): large blocks from the heap, no trimming
STEADY_MALLOC = {'MALLOC_MMAP_THRESHOLD_': str(32 << 20), 'MALLOC_TRIM_THRESHOLD_': str(256 << 20)}


def steady_allocator() -> None:
    """
    Re-run this benchmark (once) with glibc's malloc thresholds fixed, for every method alike.

    glibc serves blocks above its mmap threshold (128 KiB at start, raised as such blocks
    are freed) with fresh pages, which fault on first touch. A method's time then depends on
    what ran before it in the process: kiss-icp's per-scan time on the outdoor pair was 7.2
    ms in a fresh process and 2.9-4.2 ms after the simulated sequences (bench/odometry.py),
    2.6-3.1 ms with these thresholds fixed (ours: 6.1-7.0 either way). Fixed thresholds
    make the peers' figures, and the ratios, independent of the order of the runs.
    """
    if all(os.environ.get(k) == v for k, v in STEADY_MALLOC.items()):
        return
    env = dict(os.environ, **STEADY_MALLOC)
    os.execve(sys.executable, [sys.executable] + sys.argv, env)


def read_points(path: Path) -> np.ndarray:
    """Read a cloud with the package's reader (cached as .npy: the bunny PLYs are ASCII)."""
    CACHE.mkdir(exist_ok=True)
    cached = CACHE / (path.stem + '.npy')
    if cached.exists() and cached.stat().st_mtime >= path.stat().st_mtime:
        return np.load(cached)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        pts = np.asarray(rr_read(path), dtype=np.float64)
    np.save(cached, pts)
    return pts


def bunny():
    """Return (scans by name, T_world_scan by name) of the Stanford bunny."""
    poses = read_bun_conf(BUNNY / 'bun.conf')
    return {n: read_points(BUNNY / f'{n}.ply') for n in BUNNY_SCANS}, poses


def overlap(target: np.ndarray, source_in_target: np.ndarray, radius: float = 0.002) -> float:
    """Fraction of source points within ``radius`` of the target."""
    d, _ = cKDTree(target).query(source_in_target[::4], k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def bunny_pairs(scans, poses, min_overlap: float = 0.3):
    """
    Return the scan pairs overlapping by at least ``min_overlap`` both ways (23 pairs).

    Each pair is (target, source, T_target_source, overlap); the earlier scan of the list is
    the target.
    """
    out = []
    for i, a in enumerate(BUNNY_SCANS):
        for b in BUNNY_SCANS[i + 1:]:
            T = invert(poses[a]) @ poses[b]
            ov = min(overlap(scans[a], transform_points(T, scans[b])),
                     overlap(scans[b], transform_points(invert(T), scans[a])))
            if ov >= min_overlap:
                out.append((a, b, T, ov))
    return out


def perturb(T_target_source, source, angle_deg, shift_m, seed):
    """
    Rotate the true pose by ``angle_deg`` and shift it by ``shift_m``.

    The rotation is about a random axis through the aligned source's centroid, the shift is
    in a random direction.
    """
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * np.radians(angle_deg)).as_matrix()
    c = source.mean(axis=0) @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = c - R @ c + d * shift_m
    return P @ T_target_source


def errors(T, T_ref):
    """Return (translation error [m], rotation error [deg])."""
    et, er = transform_error(T, T_ref)
    return et, float(np.degrees(er))


def with_point_noise(scans, seed: int, sigma: float):
    """
    Yield the scans with every point moved by N(0, sigma^2) per axis [m].

    Far below any sensor's noise (a nanometre, 10 um): it shows how far a figure moves under
    float-level differences, which the odometry amplifies into other decisions.
    """
    rng = np.random.default_rng(seed)
    for scan in scans:
        if scan.points is not None and len(scan.points):
            scan = dataclasses.replace(
                scan, points=scan.points + rng.normal(0.0, sigma, scan.points.shape))
        yield scan
