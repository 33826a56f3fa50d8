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
    Planar (N, 2) points are keyed at z = 0 (the kernel read past a 2-column row before).
    """
    p = _xyz(points)
    return _keys(p, 1.0 / voxel_size)


def _xyz(points: Points) -> np.ndarray:
    """(N, 3) contiguous float64 coordinates; planar (N, 2) points get z = 0."""
    p = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if p.shape[1] < 3:
        p = np.ascontiguousarray(np.pad(p, ((0, 0), (0, 3 - p.shape[1]))))
    return p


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


@numba.njit(cache=True)
def _pairwise_sum(points, order, lo, n, col):
    """
    Sum of ``points[order[lo:lo + n], col]`` in numpy's pairwise order.

    Blocks of 8 partial sums up to 128 values, halves above (numpy's ``pairwise_sum``), so
    that the centroids below round exactly as ``np.add.reduceat`` did when this was numpy
    code: on quantised coordinates (the Stanford scans) exact ties between the points
    nearest a centroid are common, and the rounding decides them.
    """
    if n < 8:
        res = 0.0
        for i in range(n):
            res += points[order[lo + i], col]
        return res
    if n <= 128:
        r = np.empty(8)
        for j in range(8):
            r[j] = points[order[lo + j], col]
        i = 8
        while i < n - (n % 8):
            for j in range(8):
                r[j] += points[order[lo + i + j], col]
            i += 8
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < n:
            res += points[order[lo + i], col]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return (_pairwise_sum(points, order, lo, n2, col)
            + _pairwise_sum(points, order, lo + n2, n - n2, col))


@numba.njit(cache=True)
def _nearest_to_centroid(points, order, starts):
    """
    Row of the first point of each voxel run nearest the run's centroid.

    ``order`` sorts ``points`` by voxel and ``starts`` begins each voxel's run in it. The
    centroid is the first point plus the pairwise sum of the others (a ufunc reduction's
    order), the squared distance (x^2 + z^2) + y^2 (numpy einsum's), so that exact ties fall
    to the same point as in the numpy passes this replaced.
    """
    m = starts.shape[0]
    n = order.shape[0]
    out = np.empty(m, dtype=np.int64)
    for g in range(m):
        a = starts[g]
        b = starts[g + 1] if g + 1 < m else n
        c = b - a
        first = order[a]
        cx = (points[first, 0] + _pairwise_sum(points, order, a + 1, c - 1, 0)) / c
        cy = (points[first, 1] + _pairwise_sum(points, order, a + 1, c - 1, 1)) / c
        cz = (points[first, 2] + _pairwise_sum(points, order, a + 1, c - 1, 2)) / c
        best, arg = np.inf, first
        for r in range(a, b):
            p = order[r]
            dx = points[p, 0] - cx
            dy = points[p, 1] - cy
            dz = points[p, 2] - cz
            d2 = (dx * dx + dz * dz) + dy * dy
            if d2 < best:
                best, arg = d2, p
        out[g] = arg
    return out


def voxel_downsample(points: Points, voxel_size: float) -> np.ndarray:
    """
    Return indices of one point per voxel: the point nearest its voxel's centroid (sorted).

    Grouping by sorting, then one compiled pass over the sorted rows (4.0 -> 1.0 ms on the
    real outdoor scan's 69,000 points at 0.5 m, the same picks as the numpy passes it
    replaced), not hashing: a compiled hash grouping (0.6 against 2.0 ms on 69,000 points)
    picks another of two equidistant points, and that alone turned the degeneracy
    test's tunnel from 3 of 8 noise seeds held within 0.2 m to 1 of 8 (the tunnel's
    information ratios hang on which points are kept; see issue 9's closing note).
    """
    n = points.shape[0]
    if voxel_size <= 0 or n == 0:
        return np.arange(n)
    order, starts = _sorted_groups(points, voxel_size)
    p = _xyz(points)
    # the first point of each voxel (in the sort's order) attaining its minimum distance to
    # the centroid, in one compiled pass over the sorted rows
    return np.sort(_nearest_to_centroid(p, order, starts))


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
