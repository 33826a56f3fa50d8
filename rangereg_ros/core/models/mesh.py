"""
Triangle sets (Besl & McKay 1992, Sec. III.C, Eq. 4): exact point-triangle distances.

The closest point on a triangle follows the Voronoi regions of Ericson, "Real-Time Collision
Detection" 2005, Sec. 5.1.5; a degenerate triangle falls back to its closest edge.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

from .base import _dot, _unit, Array, ClosestPoints, Model
from .index import _PrimitiveIndex
from .polyline import closest_point_on_segments


def closest_point_on_triangles(p: Array, a: Array, b: Array, c: Array
                               ) -> Tuple[Array, Array]:
    """
    Closest points on triangles ``abc`` to ``p`` (all (N, 3)) and barycentrics (N, 3).

    Voronoi-region tests of Ericson 2005, Sec. 5.1.5 (ClosestPtPointTriangle), evaluated for all
    rows at once; the first region whose test holds wins, as in the sequential original.
    Degenerate (zero-area) triangles fall back to the closest of their three edges.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(invalid='ignore', divide='ignore'):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        den = va + vb + vc
        v_in, w_in = vb / den, vc / den
    conds = [(d1 <= 0) & (d2 <= 0),
             (d3 >= 0) & (d4 <= d3),
             (vc <= 0) & (d1 >= 0) & (d3 <= 0),
             (d6 >= 0) & (d5 <= d6),
             (vb <= 0) & (d2 >= 0) & (d6 <= 0),
             (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]
    zero = np.zeros_like(d1)
    one = np.ones_like(d1)
    v = np.select(conds, [zero, one, t_ab, zero, zero, 1 - t_bc], default=v_in)
    w = np.select(conds, [zero, zero, zero, one, t_ac, t_bc], default=w_in)
    cross = np.cross(ab, ac)
    area2 = _dot(cross, cross)
    scale2 = np.maximum(np.maximum(_dot(ab, ab), _dot(ac, ac)), 1e-300)
    bad = ~(np.isfinite(v) & np.isfinite(w)) | (area2 <= 1e-24 * scale2 * scale2)
    bary = np.stack([1 - v - w, v, w], axis=1)
    point = a + v[:, None] * ab + w[:, None] * ac
    if np.any(bad):
        pb, ab_, bb, cb = p[bad], a[bad], b[bad], c[bad]
        best = None
        for (s, e, i0, i1) in ((ab_, bb, 0, 1), (bb, cb, 1, 2), (cb, ab_, 2, 0)):
            x, t = closest_point_on_segments(pb, s, e)
            dist = _dot(pb - x, pb - x)
            br = np.zeros((pb.shape[0], 3))
            br[:, i0] = 1 - t
            br[:, i1] = t
            if best is None:
                best = [x, dist, br]
            else:
                m = dist < best[1]
                best[0][m], best[1][m], best[2][m] = x[m], dist[m], br[m]
        point[bad], bary[bad] = best[0], best[2]
    return point, bary


class TriangleMesh(Model):
    """
    A triangle set (Besl & McKay Sec. III.C) with exact point-triangle closest points.

    Normals of a closest point are the face normal of its triangle (right-handed with the
    vertex order). Vertex normals are area-weighted averages of face normals.
    """

    dim = 3

    def __init__(self, vertices, faces) -> None:
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise ValueError(f'Expected `vertices` to have shape (V, 3), V >= 3, got {v.shape}')
        if not np.all(np.isfinite(v)):
            raise ValueError('`vertices` contains NaN or infinite coordinates')
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f'Expected `faces` to have shape (F, 3), F > 0, got {f.shape}')
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError('`faces` must hold integer vertex indices')
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f'`faces` index vertices outside [0, {v.shape[0] - 1}]')
        self.vertices = v
        self.faces = f.astype(np.intp)
        a, b, c = (v[self.faces[:, k]] for k in range(3))
        self._abc = (a, b, c)
        cross = np.cross(b - a, c - a)
        self.face_normals, norm = _unit(cross)
        self.areas = 0.5 * norm
        centroid = (a + b + c) / 3.0
        radius = np.sqrt(np.max(np.stack([_dot(x - centroid, x - centroid)
                                          for x in (a, b, c)]), axis=0))
        self.centroids = centroid
        self._index = _PrimitiveIndex(centroid, radius)
        self._vertex_normals = None

    @property
    def vertex_normals(self) -> Array:
        """Area-weighted vertex normals (unit; zero for unreferenced vertices)."""
        if self._vertex_normals is None:
            acc = np.zeros_like(self.vertices)
            weighted = self.face_normals * self.areas[:, None]
            for k in range(3):
                np.add.at(acc, self.faces[:, k], weighted)
            self._vertex_normals = _unit(acc)[0]
        return self._vertex_normals

    @property
    def area(self) -> float:
        return float(self.areas.sum())

    def _tri_distance(self, q: Array, prim: Array) -> Tuple[Array, Array]:
        a, b, c = (x[prim] for x in self._abc)
        p, _ = closest_point_on_triangles(q, a, b, c)
        return p, _dot(q - p, q - p)

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        p, d2, i = self._index.search(q, self._tri_distance)
        normals = self.face_normals[i].copy()
        flat = ~np.any(normals != 0, axis=1)
        if np.any(flat):
            normals[flat] = _unit(q[flat] - p[flat])[0]
        return ClosestPoints(p, normals, np.sqrt(d2), i)

    def barycentric(self, points: Array, index: Array) -> Array:
        """Barycentric coordinates of ``points`` (N, 3) in triangles ``index`` (N,)."""
        a, b, c = (x[index] for x in self._abc)
        return closest_point_on_triangles(np.asarray(points, dtype=float), a, b, c)[1]

    def sample_points(self, spacing: float, seed: int = 0, return_normals: bool = False):
        """Area-weighted random surface samples, about one per ``spacing**2`` of area."""
        s = self._check_spacing(spacing)
        rng = np.random.default_rng(seed)
        total = self.area
        m = int(max(1, np.ceil(total / (s * s))))
        if m > 50_000_000:
            raise ValueError(f'spacing {s} asks for {m} samples; use a larger spacing')
        face = rng.choice(len(self.areas), size=m, p=self.areas / total)
        r1, r2 = rng.random(m), rng.random(m)
        sq = np.sqrt(r1)
        a, b, c = (x[face] for x in self._abc)
        pts = (1 - sq)[:, None] * a + (sq * (1 - r2))[:, None] * b + (sq * r2)[:, None] * c
        if return_normals:
            return pts, self.face_normals[face].copy()
        return pts

    def bounds(self) -> Tuple[Array, Array]:
        used = self.vertices[np.unique(self.faces)]
        return used.min(axis=0), used.max(axis=0)
