"""
Voxel grids: the one voxel key, downsampling, and the voxel edge for a point budget.

Every voxel computation of the package goes through :func:`voxel_keys`, so the sampling
stage, the models and the odometry's local map agree on which voxel a point is in.
"""

from __future__ import annotations

import numba
import numpy as np

from .types import Points

_KEY_BITS = 21
_KEY_OFF = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1


@numba.njit(cache=True)
def _keys(points, inv):
    n = points.shape[0]
    out = np.empty(n, dtype=np.int64)
    for r in range(n):
        key = np.int64(0)
        for a in range(3):
            c = np.int64(np.floor(points[r, a] * inv)) + _KEY_OFF
            key = (key << _KEY_BITS) | min(max(c, 0), _KEY_MASK)
        out[r] = key
    return out


def voxel_keys(points: Points, voxel_size: float) -> np.ndarray:
    """
    One int64 key per point naming its voxel of edge ``voxel_size``.

    The key packs the integer voxel coordinates, 21 bits per axis, so it is absolute (the
    same voxel gets the same key in every call, as a map needs) and exact within +-2^20
    voxels of the origin; coordinates beyond that are clamped to the outermost voxel.
    """
    p = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    return _keys(p, 1.0 / voxel_size)


def _sorted_groups(points: Points, voxel_size: float):
    """(order sorting the points by voxel, start of each voxel's run in that order)."""
    keys = voxel_keys(points, voxel_size)
    order = np.argsort(keys)
    ks = keys[order]
    head = np.ones(ks.shape[0], dtype=bool)
    head[1:] = ks[1:] != ks[:-1]
    return order, np.flatnonzero(head)


def first_per_voxel(points: Points, voxel_size: float) -> np.ndarray:
    """Return the indices (sorted) of one point in each voxel, any point of it."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    order, starts = _sorted_groups(points, voxel_size)
    return np.sort(order[starts])


def voxel_downsample(points: Points, voxel_size: float) -> np.ndarray:
    """
    Return indices of one point per voxel: the point nearest its voxel's centroid (sorted).

    Grouping by sorting, not hashing: a compiled hash grouping (0.6 against 2.0 ms on 69,000
    points) picks another of two equidistant points, and that alone turned the degeneracy
    test's tunnel from 3 of 8 noise seeds held within 0.2 m to 1 of 8 (the tunnel's
    information ratios hang on which points are kept; see issue 9's closing note).
    """
    n = points.shape[0]
    if voxel_size <= 0 or n == 0:
        return np.arange(n)
    order, starts = _sorted_groups(points, voxel_size)
    counts = np.diff(np.r_[starts, n])
    sp = points[order]
    centroids = np.add.reduceat(sp, starts, axis=0) / counts[:, None]
    diff = sp - np.repeat(centroids, counts, axis=0)
    d2 = np.einsum('ij,ij->i', diff, diff)
    # the first point of each voxel attaining its minimum distance to the centroid
    best = np.repeat(np.minimum.reduceat(d2, starts), counts)
    hit = np.flatnonzero(d2 <= best)
    first = hit[np.r_[True, np.searchsorted(starts, hit[1:], 'right')
                      != np.searchsorted(starts, hit[:-1], 'right')]]
    return np.sort(order[first])


def voxel_count(points: Points, voxel_size: float) -> int:
    """Count the occupied voxels of edge ``voxel_size``."""
    return int(np.unique(voxel_keys(points, voxel_size)).shape[0])


def voxel_size_for_count(points: Points, target: int) -> float:
    """
    Voxel edge giving about ``target`` occupied voxels.

    Samples of a surface occupy ``N(v) ~ A / v^2`` voxels, so two secant steps on
    ``log N`` against ``log v`` from a bounding-box guess land close to the target.
    """
    n = points.shape[0]
    if n <= target or n < 2:
        return 0.0
    ext = points.max(axis=0) - points.min(axis=0)
    v = max(float(np.linalg.norm(ext)) / np.sqrt(target), 1e-9)
    slope = -2.0
    c = voxel_count(points, v)
    for _ in range(4):
        if abs(np.log(c / target)) < 0.1:
            break
        v_new = v * np.exp(np.log(target / c) / slope)
        c_new = voxel_count(points, v_new)
        if c_new != c and v_new != v:
            slope = float(np.clip(np.log(c_new / c) / np.log(v_new / v), -3.0, -0.5))
        v, c = v_new, c_new
    return v
