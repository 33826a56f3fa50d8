"""
Voxel grids: the one voxel key, downsampling, and the voxel edge for a point budget.

Every voxel computation of the package goes through :func:`voxel_keys`, so the sampling
stage, the models and the odometry's local map agree on which voxel a point is in.
"""

from __future__ import annotations

import numpy as np

from .types import Points

_KEY_BITS = 21
_KEY_OFF = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1


def voxel_keys(points: Points, voxel_size: float) -> np.ndarray:
    """
    One int64 key per point naming its voxel of edge ``voxel_size``.

    The key packs the integer voxel coordinates, 21 bits per axis, so it is absolute (the
    same voxel gets the same key in every call, as a map needs) and exact within +-2^20
    voxels of the origin; coordinates beyond that are clamped to the outermost voxel.
    """
    ijk = np.floor(np.asarray(points)[:, :3] * (1.0 / voxel_size)).astype(np.int64) + _KEY_OFF
    np.clip(ijk, 0, _KEY_MASK, out=ijk)
    return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]


def _group_heads(sorted_keys: np.ndarray) -> np.ndarray:
    head = np.ones(sorted_keys.shape[0], dtype=bool)
    head[1:] = sorted_keys[1:] != sorted_keys[:-1]
    return head


def first_per_voxel(points: Points, voxel_size: float) -> np.ndarray:
    """Return the indices (sorted) of one point in each voxel, any point of it."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    keys = voxel_keys(points, voxel_size)
    order = np.argsort(keys)
    return np.sort(order[_group_heads(keys[order])])


def voxel_downsample(points: Points, voxel_size: float) -> np.ndarray:
    """Return indices of one point per voxel: the point nearest its voxel's centroid (sorted)."""
    n = points.shape[0]
    if voxel_size <= 0 or n == 0:
        return np.arange(n)
    keys = voxel_keys(points, voxel_size)
    order = np.argsort(keys)
    starts = np.flatnonzero(_group_heads(keys[order]))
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
