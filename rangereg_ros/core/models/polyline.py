"""Line-segment sets (Besl & McKay 1992, Sec. III.B, Eq. 3): exact point-segment distances."""

from __future__ import annotations

from typing import Tuple

import numpy as np

from .base import _coordinates, _dot, _pad3, _towards, _unit, Array, ClosestPoints, Model
from .index import _PrimitiveIndex


def closest_point_on_segments(q: Array, a: Array, b: Array) -> Tuple[Array, Array]:
    """
    Closest points on segments ``a-b`` to ``q`` (all (N, 3)) and the parameters t in [0, 1].

    Besl & McKay Sec. III.B: the projection onto the line, clamped to the segment.
    """
    d = b - a
    dd = _dot(d, d)
    with np.errstate(invalid='ignore', divide='ignore'):
        t = np.where(dd > 0, _dot(q - a, d) / dd, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return a + t[:, None] * d, t


class Polyline(Model):
    """
    A line-segment set (Besl & McKay Sec. III.B): polylines or arbitrary segment lists.

    ``vertices`` (V, 2) or (V, 3); ``segments`` (S, 2) vertex indices, or None for the
    polyline through the vertices in order (``closed`` adds the last-to-first segment).
    Normals: for 2D the segment's in-plane normal ``(dy, -dx) / |d|`` (outward for a
    counter-clockwise polygon); for 3D the unit vector towards the query.
    """

    def __init__(self, vertices, segments=None, closed: bool = False) -> None:
        v = _coordinates(vertices, 'vertices', 'V', 2)
        self.dim = v.shape[1]
        self.vertices = _pad3(v)
        nv = v.shape[0]
        if segments is None:
            idx = np.arange(nv)
            segs = np.stack([idx[:-1], idx[1:]], axis=1)
            if closed:
                segs = np.vstack([segs, [[nv - 1, 0]]])
        else:
            segs = np.asarray(segments)
            if segs.ndim != 2 or segs.shape[1] != 2 or segs.shape[0] == 0:
                raise ValueError(f'Expected `segments` to have shape (S, 2), got {segs.shape}')
            if not np.issubdtype(segs.dtype, np.integer):
                raise ValueError('`segments` must hold integer vertex indices')
            if segs.min() < 0 or segs.max() >= nv:
                raise ValueError(f'`segments` index vertices outside [0, {nv - 1}]')
        self.segments = segs.astype(np.intp)
        a, b = self.vertices[self.segments[:, 0]], self.vertices[self.segments[:, 1]]
        self._a, self._d = a, b - a
        self.lengths = np.linalg.norm(self._d, axis=1)
        n2 = np.stack([self._d[:, 1], -self._d[:, 0], np.zeros(len(a))], axis=1)
        self.segment_normals = _unit(n2)[0]
        self._index = _PrimitiveIndex(a + 0.5 * self._d, 0.5 * self.lengths)

    @classmethod
    def from_segments(cls, starts, ends) -> 'Polyline':
        """Build a segment set from matching start and end points, each (S, 2) or (S, 3)."""
        s = np.asarray(starts, dtype=np.float64)
        e = np.asarray(ends, dtype=np.float64)
        if s.shape != e.shape or s.ndim != 2:
            raise ValueError(f'Expected `starts` and `ends` of equal shape (S, 3) or (S, 2), '
                             f'got {s.shape} and {e.shape}')
        n = s.shape[0]
        segs = np.stack([np.arange(n), np.arange(n, 2 * n)], axis=1)
        return cls(np.vstack([s, e]), segs)

    def _seg_distance(self, q: Array, prim: Array) -> Tuple[Array, Array]:
        a, d = self._a[prim], self._d[prim]
        p, _ = closest_point_on_segments(q, a, a + d)
        return p, _dot(q - p, q - p)

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        p, d2, i = self._index.search(q, self._seg_distance)
        dist = np.sqrt(d2)
        if self.dim == 2:
            normals = self.segment_normals[i].copy()
        else:
            normals = _towards(q, p, float(np.linalg.norm(np.ptp(self.vertices, axis=0))))
        return ClosestPoints(p, normals, dist, i)

    def sample_points(self, spacing: float) -> Array:
        s = self._check_spacing(spacing)
        counts = np.maximum(1, np.ceil(self.lengths / s).astype(int))
        seg = np.repeat(np.arange(len(counts)), counts)
        start = np.repeat(np.cumsum(counts) - counts, counts)
        t = (np.arange(seg.size) - start + 0.5) / counts[seg]
        pts = self._a[seg] + t[:, None] * self._d[seg]
        return np.vstack([pts, self.vertices[np.unique(self.segments)]])

    def bounds(self) -> Tuple[Array, Array]:
        used = self.vertices[np.unique(self.segments)]
        return used.min(axis=0), used.max(axis=0)
