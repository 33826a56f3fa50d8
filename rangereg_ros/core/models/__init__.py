"""
Registration targets: every geometric data type of Besl & McKay 1992 with exact closest points.

Besl & McKay, "A Method for Registration of 3-D Shapes", PAMI 14(2), 1992, Sec. III lists the
representations a model shape may take: point sets, line segment sets (polylines), triangle
sets (meshes), implicit curves and surfaces ``g(r) = 0`` and parametric curves and surfaces
``r(u)``, ``r(u, v)``; Sec. III.A-G give the point-to-shape distance for each. Every class here
answers the same vectorised query ``closest_points(query)`` exactly:

- ``PointSet``: a k-d tree (Sec. III.A, Eq. 2).
- ``Polyline`` and ``TriangleMesh``: exact point-segment (Sec. III.B, Eq. 3) and point-triangle
  distances (Sec. III.C, Eq. 4; regions as in Ericson, "Real-Time Collision Detection" 2005,
  Sec. 5.1.5) with candidate pruning that stays exact: primitives are indexed by their
  bounding spheres (centre, radius rho) in radius classes, and a class is searched until its
  next candidate's centre is farther than ``best + rho_max``, so no primitive that could be
  closer is skipped.
- Implicit models (Sec. III.F): Newton's method on the Lagrange conditions
  ``x - q + lambda grad f(x) = 0, f(x) = 0`` from the nearest point of a dense sampling of the
  zero set, with step halving; the result is verified to be no farther than that sample.
- Parametric models (Sec. III.D-E): Newton's method on ``(u, v)`` minimising
  ``|x(u, v) - q|^2`` from the best point of a sampled grid, with an active set at the bounds
  of a bounded domain and wrapping of periodic parameters.

Built-in analytic primitives (plane, sphere, cylinder, torus, ellipsoid, superquadric and the
2D circle and ellipse, the 3D helix) come from :func:`primitive` or a spec string
``'sphere:radius=0.5,center=0;0;0'`` (:func:`parse_primitive_spec`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import estimate_features, so3_exp
from ..voxel import voxel_downsample

Array = np.ndarray

__all__ = [
    'ClosestPoints', 'Model', 'PointSet', 'Polyline', 'TriangleMesh', 'ImplicitCurve',
    'ImplicitSurface', 'ParametricCurve', 'ParametricSurface', 'primitive',
    'parse_primitive_spec', 'is_primitive_spec', 'PRIMITIVES',
    'closest_point_on_segments', 'closest_point_on_triangles',
]


@dataclass
class ClosestPoints:
    """
    Answer of :meth:`Model.closest_points` for N queries.

    ``normals`` are unit surface normals at the closest points; for 2D models the in-plane
    normal, for 3D curves the unit vector from the closest point towards the query (zero on the
    curve). ``index`` is the point / segment / triangle index, -1 for analytic models.
    ``params`` holds the curve / surface parameters of the closest points for parametric models.
    """

    points: Array
    normals: Array
    distances: Array
    index: Array
    params: Optional[Array] = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _dot(a: Array, b: Array) -> Array:
    return np.einsum('...i,...i->...', a, b)


def _unit(v: Array) -> Tuple[Array, Array]:
    n = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid='ignore', divide='ignore'):
        u = np.where(n[..., None] > 0, v / n[..., None], 0.0)
    return u, n


def _towards(q: Array, p: Array, scale: float) -> Array:
    """
    Return unit vectors from p to q.

    They are zero where q lies on the model (within 1e-12 of its size).
    """
    u, n = _unit(q - p)
    u[n <= 1e-12 * scale] = 0.0
    return u


def _pad3(a: Array) -> Array:
    if a.shape[-1] == 3:
        return a
    out = np.zeros(a.shape[:-1] + (3,))
    out[..., :a.shape[-1]] = a
    return out


def _vec(value, n: int, name: str) -> Array:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size == 1 and n > 1:
        a = np.repeat(a, n)
    if a.size != n or not np.all(np.isfinite(a)):
        raise ValueError(f'Expected `{name}` to be {n} finite numbers, got {value!r}')
    return a


class Model:
    """A registration target that answers exact closest-point queries."""

    dim: int = 3

    def closest_points(self, query: Array) -> ClosestPoints:
        """Closest model points to ``query`` (N, 3) (or (N, 2) for 2D models)."""
        raise NotImplementedError

    def sample_points(self, spacing: float) -> Array:
        """Roughly uniform samples on the model about ``spacing`` metres apart, (M, 3)."""
        raise NotImplementedError

    def bounds(self) -> Tuple[Array, Array]:
        """Axis-aligned bounding box (min (3,), max (3,)) of the model (z = 0 for 2D)."""
        raise NotImplementedError

    # -- helpers -------------------------------------------------------------------------
    def _query(self, query) -> Array:
        """Validate a query and return it as float64 (N, 3)."""
        q = np.asarray(query, dtype=np.float64)
        if q.ndim == 1 and q.shape[0] in (2, 3):
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] not in ((2, 3) if self.dim == 2 else (3,)):
            want = '(N, 3) or (N, 2)' if self.dim == 2 else '(N, 3)'
            raise ValueError(f'Expected `query` to have shape {want}, got {q.shape}')
        if not np.all(np.isfinite(q)):
            raise ValueError('`query` contains NaN or infinite coordinates')
        return _pad3(q)

    @staticmethod
    def _check_spacing(spacing: float) -> float:
        s = float(spacing)
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f'Expected `spacing` > 0, got {spacing!r}')
        return s

    def __repr__(self) -> str:
        lo, hi = self.bounds()
        return f'{type(self).__name__}(dim={self.dim}, bounds={lo.round(4)}..{hi.round(4)})'


# ------------------------------------------------------------------------------------------
# Discrete models
# ------------------------------------------------------------------------------------------

class PointSet(Model):
    """
    A point set (Besl & McKay Sec. III.A): closest point by k-d tree.

    Normals are the given ones or, if none are given, PCA normals of the 15 nearest
    neighbours (estimated on first use).
    """

    def __init__(self, points, normals=None) -> None:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or p.shape[0] == 0:
            raise ValueError(f'Expected `points` to have shape (N, 3) or (N, 2), N > 0, '
                             f'got {p.shape}')
        if not np.all(np.isfinite(p)):
            raise ValueError('`points` contains NaN or infinite coordinates')
        self.dim = p.shape[1]
        self.points = _pad3(p)
        self._normals = None
        if normals is not None:
            n = np.asarray(normals, dtype=np.float64)
            if n.shape[0] != p.shape[0] or n.ndim != 2 or n.shape[1] not in (2, 3):
                raise ValueError(f'Expected `normals` to have shape {p.shape}, got {n.shape}')
            self._normals = _unit(_pad3(n))[0]
        self.tree = cKDTree(self.points)

    @property
    def normals(self) -> Array:
        if self._normals is None:
            if self.dim == 2:
                self._normals = _pca_normals_2d(self.points, self.tree)
            else:
                self._normals = estimate_features(self.points, k=15, tree=self.tree).normals
        return self._normals

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        d, i = self.tree.query(q, k=1)
        i = np.asarray(i, dtype=np.intp)
        return ClosestPoints(self.points[i].copy(), self.normals[i].copy(), np.asarray(d), i)

    def sample_points(self, spacing: float) -> Array:
        return self.points[voxel_downsample(self.points, self._check_spacing(spacing))].copy()

    def bounds(self) -> Tuple[Array, Array]:
        return self.points.min(axis=0), self.points.max(axis=0)


def _pca_normals_2d(points: Array, tree: cKDTree, k: int = 8) -> Array:
    n = points.shape[0]
    out = np.zeros((n, 3))
    if n < 2:
        out[:, 1] = 1.0
        return out
    _, idx = tree.query(points, k=min(k, n))
    nb = points[idx][..., :2]
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum('nki,nkj->nij', d, d)
    _, vecs = np.linalg.eigh(cov)
    out[:, :2] = vecs[:, :, 0]
    return out


class _PrimitiveIndex:
    """
    Exact nearest-primitive search over bounding spheres, grouped into radius classes.

    A primitive j with bounding sphere (c_j, rho_j) is at least ``|q - c_j| - rho_j`` away,
    so within a class of largest radius R a k-nearest-centre search can stop once the k-th
    centre is farther than ``best + R``; of the k candidates only those whose lower bound is
    below the best distance so far are evaluated exactly.
    """

    def __init__(self, centers: Array, radii: Array) -> None:
        self.n = centers.shape[0]
        self.radii = radii
        med = max(float(np.median(radii)), 1e-300)
        cls = np.floor(2 * np.log2(np.maximum(radii, med) / med)).astype(int)
        self.classes = []
        for c in np.unique(cls):
            members = np.flatnonzero(cls == c)
            self.classes.append((members, cKDTree(centers[members]),
                                 float(radii[members].max())))

    def search(self, q: Array, distance: Callable[[Array, Array], Tuple[Array, Array]]
               ) -> Tuple[Array, Array, Array]:
        """Return (best point (N,3), best squared distance (N,), primitive index (N,))."""
        n = q.shape[0]
        best_d2 = np.full(n, np.inf)
        best_p = np.zeros((n, 3))
        best_i = np.full(n, -1, dtype=np.intp)
        for members, tree, rmax in self.classes:
            m = members.shape[0]
            pending = np.arange(n)
            k_prev, k = 0, min(16, m)
            while pending.size:
                chunk_size = max(1, 4_000_000 // k)
                still = []
                for s in range(0, pending.size, chunk_size):
                    rows = pending[s:s + chunk_size]
                    dd, ii = tree.query(q[rows], k=k)
                    dd = np.asarray(dd).reshape(rows.size, k)
                    ii = np.asarray(ii).reshape(rows.size, k)
                    lo_col = k_prev
                    if k_prev == 0:
                        # the triangle / segment of the nearest centre gives the first bound
                        first_p, first_d2 = distance(q[rows], members[ii[:, 0]])
                        better = first_d2 < best_d2[rows]
                        rb = rows[better]
                        best_d2[rb] = first_d2[better]
                        best_p[rb] = first_p[better]
                        best_i[rb] = members[ii[better, 0]]
                        lo_col = 1
                    prim = members[ii[:, lo_col:]]
                    lower = dd[:, lo_col:] - self.radii[prim]
                    need = (lower <= 0) | (lower * lower < best_d2[rows, None])
                    r, c = np.nonzero(need)
                    if r.size:
                        cand = prim[r, c]
                        p, d2 = distance(q[rows[r]], cand)
                        order = np.lexsort((d2, r))
                        first = np.ones(order.size, dtype=bool)
                        first[1:] = r[order[1:]] != r[order[:-1]]
                        sel = order[first]
                        rr = rows[r[sel]]
                        better = d2[sel] < best_d2[rr]
                        sel, rr = sel[better], rr[better]
                        best_d2[rr] = d2[sel]
                        best_p[rr] = p[sel]
                        best_i[rr] = cand[sel]
                    if k < m:
                        bound = dd[:, -1] - rmax
                        open_ = (bound <= 0) | (bound * bound < best_d2[rows])
                        still.append(rows[open_])
                pending = np.concatenate(still) if still else np.zeros(0, dtype=np.intp)
                k_prev, k = k, min(4 * k, m)
        return best_p, best_d2, best_i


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


class Polyline(Model):
    """
    A line-segment set (Besl & McKay Sec. III.B): polylines or arbitrary segment lists.

    ``vertices`` (V, 2) or (V, 3); ``segments`` (S, 2) vertex indices, or None for the
    polyline through the vertices in order (``closed`` adds the last-to-first segment).
    Normals: for 2D the segment's in-plane normal ``(dy, -dx) / |d|`` (outward for a
    counter-clockwise polygon); for 3D the unit vector towards the query.
    """

    def __init__(self, vertices, segments=None, closed: bool = False) -> None:
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] not in (2, 3) or v.shape[0] < 2:
            raise ValueError(f'Expected `vertices` to have shape (V, 3) or (V, 2), V >= 2, '
                             f'got {v.shape}')
        if not np.all(np.isfinite(v)):
            raise ValueError('`vertices` contains NaN or infinite coordinates')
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


# ------------------------------------------------------------------------------------------
# Analytic models
# ------------------------------------------------------------------------------------------

def _frame_from_axis(axis) -> Array:
    """Right-handed rotation whose third column is the unit ``axis``."""
    a = _vec(axis, 3, 'axis')
    n = np.linalg.norm(a)
    if n == 0:
        raise ValueError('`axis` / `normal` must be non-zero')
    e3 = a / n
    helper = np.array([1.0, 0, 0]) if abs(e3[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, e3)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(e3, e1), e3], axis=1)


def _rotation(rotation=None, rotvec=None) -> Array:
    if rotation is not None:
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise ValueError('`rotation` must be a 3x3 rotation matrix')
        return R
    if rotvec is not None:
        return so3_exp(_vec(rotvec, 3, 'rotvec'))
    return np.eye(3)


def _finite_difference_jacobian(fun: Callable[[Array], Array], x: Array, h: Array) -> Array:
    """Central-difference Jacobian of a vector field (N, d) -> (N, d), returns (N, d, d)."""
    n, d = x.shape
    out = np.empty((n, d, d))
    for j in range(d):
        e = np.zeros(d)
        e[j] = h
        out[:, :, j] = (fun(x + e) - fun(x - e)) / (2 * h)
    return out


class _ImplicitModel(Model):
    """Common machinery of ImplicitCurve (d = 2) and ImplicitSurface (d = 3)."""

    def __init__(self, f: Callable[[Array], Array], grad: Callable[[Array], Array],
                 bounds: Tuple[Sequence[float], Sequence[float]],
                 hessian: Optional[Callable[[Array], Array]] = None,
                 sampler: Optional[Callable[[float], Array]] = None,
                 seed_spacing: Optional[float] = None,
                 exact: Optional[Callable[[Array], Tuple[Array, Array]]] = None,
                 name: str = 'implicit') -> None:
        d = self.dim
        lo, hi = _vec(bounds[0], d, 'bounds[0]'), _vec(bounds[1], d, 'bounds[1]')
        if np.any(hi <= lo):
            raise ValueError(f'bounds must have min < max, got {lo} and {hi}')
        self.f, self.grad, self.hessian = f, grad, hessian
        self._lo, self._hi = lo, hi
        self.scale = float(np.linalg.norm(hi - lo))
        self._sampler = sampler
        self._exact = exact
        self.name = name
        self.seed_spacing = float(seed_spacing) if seed_spacing else self.scale / 200.0
        self._seeds: Optional[Array] = None
        self._seed_tree: Optional[cKDTree] = None
        self.last_fallbacks = 0

    # -- zero-set sampling ----------------------------------------------------------------
    def _project(self, x: Array, iterations: int = 30) -> Tuple[Array, Array]:
        """Newton steps along the gradient onto f = 0; returns (points, converged mask)."""
        x = x.copy()
        ok = np.zeros(x.shape[0], dtype=bool)
        for _ in range(iterations):
            fx, g = self.f(x), self.grad(x)
            gg = _dot(g, g)
            with np.errstate(invalid='ignore', divide='ignore'):
                step = np.where(gg[:, None] > 0, (fx / gg)[:, None] * g, 0.0)
            x = x - step
            ok = np.linalg.norm(step, axis=1) <= 1e-12 * self.scale
            if np.all(ok):
                break
        ok &= np.abs(self.f(x)) <= 1e-9 * np.linalg.norm(self.grad(x), axis=1) * self.scale
        return x, ok

    def _zero_set_samples(self, spacing: float) -> Array:
        if self._sampler is not None:
            pts = np.asarray(self._sampler(spacing), dtype=np.float64)[:, :self.dim]
        else:
            ext = self._hi - self._lo
            res = np.maximum(2, np.ceil(ext / (0.5 * spacing)).astype(int) + 1)
            if np.prod(res) > 4_000_000:
                raise ValueError(f'{self.name}: spacing {spacing:g} needs a {res} grid over '
                                 f'the bounds; use a larger spacing')
            axes = [np.linspace(self._lo[k], self._hi[k], res[k]) for k in range(self.dim)]
            grid = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, self.dim)
            fx = self.f(grid)
            gn = np.linalg.norm(self.grad(grid), axis=1)
            cell = float(np.linalg.norm(ext / (res - 1)))
            with np.errstate(invalid='ignore', divide='ignore'):
                near = np.abs(fx) <= gn * cell
            pts, ok = self._project(grid[near])
            pts = pts[ok]
            inside = np.all((pts >= self._lo - cell) & (pts <= self._hi + cell), axis=1)
            pts = pts[inside]
        if pts.shape[0] == 0:
            raise ValueError(f'{self.name}: found no points of the zero set within the bounds')
        keep = voxel_downsample(_pad3(pts), spacing)
        return pts[keep]

    def seeds(self) -> Array:
        """Return the dense zero-set sampling that starts every closest-point search, (M, d)."""
        if self._seeds is None:
            self._seeds = self._zero_set_samples(self.seed_spacing)
            self._seed_tree = cKDTree(self._seeds)
        return self._seeds

    # -- closest point --------------------------------------------------------------------
    def _hess(self, x: Array) -> Array:
        if self.hessian is not None:
            return self.hessian(x)
        return _finite_difference_jacobian(self.grad, x, 1e-6 * self.scale)

    def _kkt_residual(self, q: Array, x: Array, lam: Array) -> Tuple[Array, Array, Array]:
        g = self.grad(x)
        r = np.concatenate([x - q + lam[:, None] * g, self.f(x)[:, None]], axis=1)
        return r, g, np.linalg.norm(r, axis=1)

    def _newton(self, q: Array, x: Array, max_iter: int = 60) -> Tuple[Array, Array]:
        """Newton on the Lagrange conditions of min |x - q|^2 s.t. f(x) = 0 (B&M Sec. III.F)."""
        n, d = x.shape
        g = self.grad(x)
        gg = np.maximum(_dot(g, g), 1e-300)
        lam = -_dot(g, x - q) / gg
        tol = 1e-13 * self.scale
        conv = np.zeros(n, dtype=bool)
        act = np.arange(n)
        eye = np.eye(d)
        for _ in range(max_iter):
            if act.size == 0:
                break
            xa, la, qa = x[act], lam[act], q[act]
            r, ga, rn = self._kkt_residual(qa, xa, la)
            gn = np.linalg.norm(ga, axis=1)
            done = (np.linalg.norm(r[:, :d], axis=1) <= tol) & \
                (np.abs(r[:, d]) <= tol * np.maximum(gn, 1e-300))
            conv[act[done]] = True
            keep = ~done
            act, xa, la, qa, r, ga, rn = (act[keep], xa[keep], la[keep], qa[keep], r[keep],
                                          ga[keep], rn[keep])
            if act.size == 0:
                break
            J = np.zeros((act.size, d + 1, d + 1))
            J[:, :d, :d] = eye + la[:, None, None] * self._hess(xa)
            J[:, :d, d] = ga
            J[:, d, :d] = ga
            try:
                step = np.linalg.solve(J, -r[..., None])[..., 0]
            except np.linalg.LinAlgError:
                step = np.stack([np.linalg.lstsq(Jk, -rk, rcond=None)[0]
                                 for Jk, rk in zip(J, r)])
            step = np.where(np.isfinite(step), step, 0.0)
            alpha = np.ones(act.size)
            xn, ln = xa + step[:, :d], la + step[:, d]
            for _ in range(12):
                _, _, rn_new = self._kkt_residual(qa, xn, ln)
                worse = ~(rn_new < rn) & (rn_new > tol)
                if not np.any(worse):
                    break
                alpha[worse] *= 0.5
                xn[worse] = xa[worse] + alpha[worse, None] * step[worse, :d]
                ln[worse] = la[worse] + alpha[worse] * step[worse, d]
            x[act], lam[act] = xn, ln
        if act.size:
            r, ga, _ = self._kkt_residual(q[act], x[act], lam[act])
            gn = np.linalg.norm(ga, axis=1)
            ok = (np.linalg.norm(r[:, :d], axis=1) <= 1e-9 * self.scale) & \
                (np.abs(r[:, d]) <= 1e-9 * self.scale * gn)
            conv[act[ok]] = True
        return x, conv

    def _constrained(self, q: Array, x0: Array) -> Array:
        """
        Fallback: SLSQP on min |x - q|^2 s.t. f(x) = 0, one query at a time.

        Used where Newton did not converge or ended farther than its seed (e.g. at the
        creases of a superquadric with an exponent above 1, where f is not twice
        differentiable).
        """
        from scipy.optimize import minimize
        out = x0.copy()
        s = self.scale
        for k in range(q.shape[0]):
            qk = q[k] / s

            def obj(y, qk=qk):
                r = y - qk
                return 0.5 * float(r @ r), r

            cons = {'type': 'eq', 'fun': lambda y: self.f((y * s)[None])[0],
                    'jac': lambda y: self.grad((y * s)[None])[0] * s}
            res = minimize(obj, x0[k] / s, jac=True, method='SLSQP', constraints=[cons],
                           options={'ftol': 1e-16, 'maxiter': 200})
            y, _ = self._project(res.x[None] * s, iterations=50)
            out[k] = y[0]
        return out

    def _closest_local(self, q: Array) -> Tuple[Array, Array]:
        """Closest points (N, d) on f = 0 and the number of queries that needed the fallback."""
        self.seeds()
        d_seed, i_seed = self._seed_tree.query(q, k=1)
        x0 = self._seeds[i_seed].copy()
        x, conv = self._newton(q, x0.copy())
        dist = np.linalg.norm(x - q, axis=1)
        slack = 1e-9 * self.scale
        bad = ~conv | ~(dist <= d_seed + slack) | ~np.all(np.isfinite(x), axis=1)
        self.last_fallbacks = int(bad.sum())
        if np.any(bad):
            xb = self._constrained(q[bad], x0[bad])
            xb2, conv2 = self._newton(q[bad], xb.copy())
            db = np.linalg.norm(xb - q[bad], axis=1)
            db2 = np.linalg.norm(xb2 - q[bad], axis=1)
            use2 = conv2 & (db2 <= db + slack)
            xb[use2] = xb2[use2]
            fallback_d = np.linalg.norm(xb - q[bad], axis=1)
            # keep the seed itself if every search came out farther (never worse than sampling)
            worse = ~(fallback_d <= d_seed[bad] + slack)
            xb[worse] = x0[bad][worse]
            x[bad] = xb
        return x, bad

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        if self._exact is not None:
            p, normals = self._exact(q[:, :self.dim])
        else:
            p, _ = self._closest_local(q[:, :self.dim])
            normals = _unit(self.grad(p))[0]
        p3 = _pad3(p)
        n3 = _pad3(normals)
        return ClosestPoints(p3, n3, np.linalg.norm(q - p3, axis=1),
                             np.full(q.shape[0], -1, dtype=np.intp))

    def value(self, points: Array) -> Array:
        """Evaluate f at ``points`` (N, d)."""
        return self.f(np.asarray(points, dtype=np.float64)[:, :self.dim])

    def sample_points(self, spacing: float) -> Array:
        return _pad3(self._zero_set_samples(self._check_spacing(spacing)))

    def bounds(self) -> Tuple[Array, Array]:
        return _pad3(self._lo), _pad3(self._hi)


class ImplicitSurface(_ImplicitModel):
    """
    An implicit surface ``f(x) = 0`` in 3D with its gradient (Besl & McKay Sec. III.F).

    ``f`` and ``grad`` map (N, 3) to (N,) and (N, 3); ``hessian`` (N, 3, 3) is optional (central
    differences of ``grad`` otherwise, which only affects the convergence rate, not the
    solution). ``bounds`` (min, max) is the region whose zero set is sampled to start each
    search (the seed spacing defaults to 1/200 of its diagonal); ``sampler(spacing)`` may
    supply points of the zero set instead. Normals are ``grad f / |grad f|``.
    """

    dim = 3

    @staticmethod
    def plane(point=(0, 0, 0), normal=(0, 0, 1), size: float = 1.0) -> 'ImplicitSurface':
        """Build the infinite plane through ``point``; ``size`` is the square sampled for seeds."""
        p, R = _vec(point, 3, 'point'), _frame_from_axis(normal)
        nrm = R[:, 2]
        half = 0.5 * float(size)

        def f(x):
            return (x - p) @ nrm

        def grad(x):
            return np.broadcast_to(nrm, x.shape).copy()

        def exact(q):
            return q - ((q - p) @ nrm)[:, None] * nrm, np.broadcast_to(nrm, q.shape).copy()

        corners = p + np.array([[i, j, 0.0] for i in (-half, half) for j in (-half, half)]) @ R.T
        para = ParametricSurface.plane(point, normal, size)
        pad = half * 1e-3
        return ImplicitSurface(f, grad, (corners.min(0) - pad, corners.max(0) + pad),
                               hessian=lambda x: np.zeros((x.shape[0], 3, 3)),
                               sampler=para.grid_samples, exact=exact, name='plane')

    @staticmethod
    def sphere(center=(0, 0, 0), radius: float = 1.0, exact: bool = True
               ) -> 'ImplicitSurface':
        """Sphere ``(|x - c|^2 - r^2) / (2 r) = 0``; closed-form closest point if ``exact``."""
        c, r = _vec(center, 3, 'center'), _positive(radius, 'radius')

        def f(x):
            d = x - c
            return (_dot(d, d) - r * r) / (2 * r)

        def grad(x):
            return (x - c) / r

        def closest(q):
            n, norm = _unit(q - c)
            n[norm == 0] = [0, 0, 1.0]
            return c + r * n, n

        para = ParametricSurface.sphere(center, radius)
        return ImplicitSurface(f, grad, (c - 1.01 * r, c + 1.01 * r),
                               hessian=lambda x: np.broadcast_to(np.eye(3) / r,
                                                                 (x.shape[0], 3, 3)).copy(),
                               sampler=para.grid_samples, exact=closest if exact else None,
                               name='sphere')

    @staticmethod
    def cylinder(center=(0, 0, 0), axis=(0, 0, 1), radius: float = 1.0, height: float = 2.0,
                 exact: bool = True) -> 'ImplicitSurface':
        """
        Infinite circular cylinder about ``axis`` through ``center``.

        ``height`` only bounds the part sampled for seeds and by :meth:`sample_points`.
        """
        c, R, r = _vec(center, 3, 'center'), _frame_from_axis(axis), _positive(radius, 'radius')
        _positive(height, 'height')
        a = R[:, 2]
        P = np.eye(3) - np.outer(a, a)

        def f(x):
            d = (x - c) @ P
            return (_dot(d, d) - r * r) / (2 * r)

        def grad(x):
            return (x - c) @ P / r

        def closest(q):
            rel = q - c
            ax = rel @ a
            n, norm = _unit(rel @ P)
            n[norm == 0] = R[:, 0]
            return c + ax[:, None] * a + r * n, n

        para = ParametricSurface.cylinder(center, axis, radius, height)
        lo, hi = para.bounds()
        return ImplicitSurface(f, grad, (lo - 0.01 * r, hi + 0.01 * r),
                               hessian=lambda x: np.broadcast_to(P / r,
                                                                 (x.shape[0], 3, 3)).copy(),
                               sampler=para.grid_samples, exact=closest if exact else None,
                               name='cylinder')

    @staticmethod
    def torus(center=(0, 0, 0), axis=(0, 0, 1), major_radius: float = 1.0,
              minor_radius: float = 0.25, exact: bool = True) -> 'ImplicitSurface':
        """Ring torus ``(|x|^2 + R^2 - r^2)^2 - 4 R^2 (x^2 + y^2) = 0`` in its local frame."""
        c, Rm = _vec(center, 3, 'center'), _frame_from_axis(axis)
        R0, r0 = _positive(major_radius, 'major_radius'), _positive(minor_radius, 'minor_radius')
        if r0 >= R0:
            raise ValueError('torus needs minor_radius < major_radius (a ring torus)')
        s = 1.0 / (4 * R0 ** 3)

        def f(x):
            y = (x - c) @ Rm
            k = _dot(y, y) + R0 * R0 - r0 * r0
            return s * (k * k - 4 * R0 * R0 * (y[:, 0] ** 2 + y[:, 1] ** 2))

        def grad(x):
            y = (x - c) @ Rm
            k = _dot(y, y) + R0 * R0 - r0 * r0
            gl = 4 * k[:, None] * y
            gl[:, :2] -= 8 * R0 * R0 * y[:, :2]
            return s * gl @ Rm.T

        def closest(q):
            y = (q - c) @ Rm
            rad, rn = _unit(np.column_stack([y[:, :2], np.zeros(len(y))]))
            rad[rn == 0] = [1.0, 0, 0]
            ring = R0 * rad                      # closest point of the tube's centre circle
            n, nn = _unit(y - ring)
            n[nn == 0] = rad[nn == 0]
            return (ring + r0 * n) @ Rm.T + c, n @ Rm.T

        para = ParametricSurface.torus(center, axis, major_radius, minor_radius)
        lo, hi = para.bounds()
        return ImplicitSurface(f, grad, (lo - 0.01 * r0, hi + 0.01 * r0),
                               sampler=para.grid_samples, exact=closest if exact else None,
                               name='torus')

    @staticmethod
    def ellipsoid(center=(0, 0, 0), radii=(1.0, 0.7, 0.5), rotation=None, rotvec=None
                  ) -> 'ImplicitSurface':
        """Ellipsoid ``sum (y_i / a_i)^2 = 1`` with ``y = R^T (x - c)`` (Newton-solved)."""
        c, R = _vec(center, 3, 'center'), _rotation(rotation, rotvec)
        a = _vec(radii, 3, 'radii')
        if np.any(a <= 0):
            raise ValueError(f'ellipsoid radii must be > 0, got {a}')
        w = 1.0 / (a * a)
        H = R @ np.diag(w) @ R.T * a.mean()

        def f(x):
            y = (x - c) @ R
            return 0.5 * a.mean() * (_dot(y * y, w) - 1.0)

        def grad(x):
            return a.mean() * ((x - c) @ R * w) @ R.T

        para = ParametricSurface.ellipsoid(center, radii, rotation=R)
        lo, hi = para.bounds()
        return ImplicitSurface(f, grad, (lo - 0.01 * a.min(), hi + 0.01 * a.min()),
                               hessian=lambda x: np.broadcast_to(H, (x.shape[0], 3, 3)).copy(),
                               sampler=para.grid_samples, name='ellipsoid')

    @staticmethod
    def superquadric(center=(0, 0, 0), radii=(1.0, 1.0, 1.0), e1: float = 0.5,
                     e2: float = 0.5, rotation=None, rotvec=None) -> 'ImplicitSurface':
        """
        Build a superellipsoid (Barr 1981).

        ``F = ((|x/a1|^(2/e2) + |y/a2|^(2/e2))^(e2/e1) + |z/a3|^(2/e1))`` and
        ``f = F^(e1/2) - 1`` (a radial, degree-1 form of the same zero set). Exponents ``e1``
        (north-south) and ``e2`` (east-west) in (0, 2].
        """
        c, R = _vec(center, 3, 'center'), _rotation(rotation, rotvec)
        a = _vec(radii, 3, 'radii')
        if np.any(a <= 0):
            raise ValueError(f'superquadric radii must be > 0, got {a}')
        e1, e2 = float(e1), float(e2)
        if not (0 < e1 <= 2 and 0 < e2 <= 2):
            raise ValueError(f'superquadric exponents must be in (0, 2], got e1={e1}, e2={e2}')
        am = float(a.mean())

        def parts(x):
            y = (x - c) @ R / a
            ay = np.abs(y)
            px, py = ay[:, 0] ** (2 / e2), ay[:, 1] ** (2 / e2)
            s = px + py
            pz = ay[:, 2] ** (2 / e1)
            F = s ** (e2 / e1) + pz
            return y, ay, s, F

        def f(x):
            _, _, _, F = parts(x)
            return am * (F ** (e1 / 2) - 1.0)

        def grad(x):
            y, ay, s, F = parts(x)
            with np.errstate(invalid='ignore', divide='ignore'):
                ss = np.where(s > 0, s ** (e2 / e1 - 1), 0.0)
                dF = np.empty_like(y)
                dF[:, :2] = (2 / e1) * ss[:, None] * ay[:, :2] ** (2 / e2 - 1) * np.sign(y[:, :2])
                dF[:, 2] = (2 / e1) * ay[:, 2] ** (2 / e1 - 1) * np.sign(y[:, 2])
                lead = np.where(F > 0, (e1 / 2) * F ** (e1 / 2 - 1), 0.0)
            gl = am * lead[:, None] * dF / a
            return np.where(np.isfinite(gl), gl, 0.0) @ R.T

        def sampler(spacing):
            m = int(np.clip(np.ceil(2 * np.pi * a.max() / spacing), 16, 2000))
            eta = np.linspace(-np.pi / 2, np.pi / 2, m // 2 + 1)
            om = np.linspace(-np.pi, np.pi, m, endpoint=False)
            ge, go = np.meshgrid(eta, om, indexing='ij')
            ce, se, co, so = (_spow(np.cos(ge), e1), _spow(np.sin(ge), e1),
                              _spow(np.cos(go), e2), _spow(np.sin(go), e2))
            y = np.stack([a[0] * ce * co, a[1] * ce * so, a[2] * se], axis=-1).reshape(-1, 3)
            return y @ R.T + c

        ext = np.abs(R) @ a
        return ImplicitSurface(f, grad, (c - 1.01 * ext, c + 1.01 * ext), sampler=sampler,
                               name='superquadric')


class ImplicitCurve(_ImplicitModel):
    """
    An implicit plane curve ``f(x, y) = 0`` with its gradient (Besl & McKay Sec. III.F).

    As :class:`ImplicitSurface` in 2D: ``f`` (N, 2) -> (N,), ``grad`` (N, 2) -> (N, 2),
    ``bounds`` 2-vectors. Queries may be (N, 2) or (N, 3) (z is the distance off the plane);
    answers are (N, 3) with z = 0 and in-plane normals ``grad f / |grad f|``.
    """

    dim = 2

    @staticmethod
    def circle(center=(0, 0), radius: float = 1.0, exact: bool = True) -> 'ImplicitCurve':
        c, r = _vec(center, 2, 'center'), _positive(radius, 'radius')

        def closest(q):
            n, norm = _unit(q - c)
            n[norm == 0] = [1.0, 0]
            return c + r * n, n

        para = ParametricCurve.circle(center, radius)
        return ImplicitCurve(lambda x: (_dot(x - c, x - c) - r * r) / (2 * r),
                             lambda x: (x - c) / r, (c - 1.01 * r, c + 1.01 * r),
                             sampler=para.grid_samples, exact=closest if exact else None,
                             name='circle')

    @staticmethod
    def ellipse(center=(0, 0), radii=(1.0, 0.5), angle: float = 0.0) -> 'ImplicitCurve':
        """Ellipse with semi-axes ``radii`` rotated by ``angle`` radians (Newton-solved)."""
        c, a = _vec(center, 2, 'center'), _vec(radii, 2, 'radii')
        if np.any(a <= 0):
            raise ValueError(f'ellipse radii must be > 0, got {a}')
        ca, sa = np.cos(angle), np.sin(angle)
        R = np.array([[ca, -sa], [sa, ca]])
        w = 1.0 / (a * a)

        def f(x):
            y = (x - c) @ R
            return 0.5 * a.mean() * (_dot(y * y, w) - 1.0)

        def grad(x):
            return a.mean() * ((x - c) @ R * w) @ R.T

        para = ParametricCurve.ellipse(center, radii, angle)
        lo, hi = para.bounds()
        return ImplicitCurve(f, grad, (lo[:2] - 0.01 * a.min(), hi[:2] + 0.01 * a.min()),
                             sampler=para.grid_samples, name='ellipse')


def _positive(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f'`{name}` must be a positive number, got {value!r}')
    return v


def _spow(x: Array, e: float) -> Array:
    """Signed power ``sign(x) |x|^e``."""
    return np.sign(x) * np.abs(x) ** e


def _wrap(u: Array, lo: Array, hi: Array, periodic: Array) -> Array:
    """Wrap periodic parameters into [lo, hi) and clamp the others to [lo, hi]."""
    span = hi - lo
    wrapped = lo + np.mod(u - lo, span)
    return np.where(periodic, wrapped, np.clip(u, lo, hi))


class _ParametricModel(Model):
    """Common machinery of ParametricCurve (p = 1) and ParametricSurface (p = 2)."""

    nparams = 1

    def __init__(self, x: Callable, dx: Callable, domain, periodic, d2x: Optional[Callable],
                 dim: int, grid: Optional[Sequence[int]], name: str) -> None:
        p = self.nparams
        dom = np.asarray(domain, dtype=np.float64).reshape(p, 2)
        if not np.all(np.isfinite(dom)) or np.any(dom[:, 1] <= dom[:, 0]):
            raise ValueError(f'{name}: domain must be finite (lo, hi) pairs with lo < hi, '
                             f'got {domain!r}')
        if dim not in (2, 3):
            raise ValueError(f'{name}: dim must be 2 or 3, got {dim}')
        self.dim = dim
        self._x, self._dx, self._d2x = x, dx, d2x
        self.lo, self.hi = dom[:, 0], dom[:, 1]
        self.periodic = np.broadcast_to(np.asarray(periodic, dtype=bool), (p,)).copy()
        self.name = name
        self.grid = tuple(int(g) for g in grid) if grid is not None else (
            (4096,) if p == 1 else (256, 256))
        self._seed_u: Optional[Array] = None
        self._seed_tree: Optional[cKDTree] = None
        extent = np.ptp(self._grid_points([64] * p)[1], axis=0)
        self.scale = max(float(np.linalg.norm(extent)), 1e-12)

    # evaluation ------------------------------------------------------------------------
    def evaluate(self, u: Array) -> Array:
        """Points x(u) for parameters (N, p); returns (N, dim)."""
        return np.asarray(self._x(*self._split(np.asarray(u, dtype=np.float64))))

    def _split(self, u: Array):
        return [u[:, k] for k in range(self.nparams)]

    def _derivs(self, u: Array) -> List[Array]:
        out = self._dx(*self._split(u))
        return [np.asarray(out)] if self.nparams == 1 else [np.asarray(o) for o in out]

    def _second(self, u: Array) -> List[Array]:
        """Second derivatives: curve [x_uu]; surface [x_uu, x_uv, x_vv]."""
        if self._d2x is not None:
            out = self._d2x(*self._split(u))
            return [np.asarray(out)] if self.nparams == 1 else [np.asarray(o) for o in out]
        h = 1e-5 * (self.hi - self.lo)
        res = []
        for k in range(self.nparams):
            e = np.zeros(self.nparams)
            e[k] = h[k]
            dp, dm = self._derivs(u + e), self._derivs(u - e)
            res.append([(a - b) / (2 * h[k]) for a, b in zip(dp, dm)])
        if self.nparams == 1:
            return [res[0][0]]
        return [res[0][0], 0.5 * (res[0][1] + res[1][0]), res[1][1]]

    def _grid_params(self, counts: Sequence[int]) -> Array:
        axes = []
        for k, m in enumerate(counts):
            m = max(2, int(m))
            axes.append(np.linspace(self.lo[k], self.hi[k], m, endpoint=not self.periodic[k]))
        mesh = np.meshgrid(*axes, indexing='ij')
        return np.stack([g.reshape(-1) for g in mesh], axis=1)

    def _grid_points(self, counts):
        u = self._grid_params(counts)
        return u, self.evaluate(u)

    def grid_samples(self, spacing: float) -> Array:
        """Points on the model about ``spacing`` apart (grid in parameters, voxel-thinned)."""
        s = self._check_spacing(spacing)
        u, x = self._grid_points([64] * self.nparams)
        counts = []
        shape = [64] * self.nparams
        xs = x.reshape(shape + [self.dim])
        for k in range(self.nparams):
            steps = np.linalg.norm(np.diff(xs, axis=k), axis=-1)
            counts.append(int(np.clip(np.ceil(steps.sum(axis=k).max() / s * 2), 4, 20000)))
        total = int(np.prod(counts))
        if total > 8_000_000:
            raise ValueError(f'{self.name}: spacing {s:g} needs {total} grid samples; '
                             'use a larger spacing')
        _, x = self._grid_points(counts)
        return x[voxel_downsample(_pad3(x), s)]

    # closest point ---------------------------------------------------------------------
    def _seeds(self):
        if self._seed_u is None:
            self._seed_u, pts = self._grid_points(self.grid)
            self._seed_tree = cKDTree(pts)
        return self._seed_u

    def _newton(self, q: Array, u: Array, max_iter: int = 60) -> Array:
        """Newton on the parameters minimising |x(u) - q|^2 / 2, with bounds (B&M III.D-E)."""
        p = self.nparams
        lo, hi, per = self.lo, self.hi, self.periodic
        tol = 1e-14 * (hi - lo)
        act = np.arange(q.shape[0])
        for _ in range(max_iter):
            if act.size == 0:
                break
            ua, qa = u[act], q[act]
            x = self.evaluate(ua)
            r = x - qa
            D = self._derivs(ua)
            S = self._second(ua)
            g = np.stack([_dot(r, Dk) for Dk in D], axis=1)
            if p == 1:
                H = (_dot(D[0], D[0]) + _dot(r, S[0]))[:, None, None]
                G = _dot(D[0], D[0])[:, None, None]
            else:
                huv = _dot(D[0], D[1])
                h01 = huv + _dot(r, S[1])
                H = np.stack([np.stack([_dot(D[0], D[0]) + _dot(r, S[0]), h01], 1),
                              np.stack([h01, _dot(D[1], D[1]) + _dot(r, S[2])], 1)], axis=1)
                G = np.stack([np.stack([_dot(D[0], D[0]), huv], 1),
                              np.stack([huv, _dot(D[1], D[1])], 1)], axis=1)
            # indefinite Hessian (far from a minimum): Gauss-Newton with Levenberg damping
            if p == 1:
                pd = H[:, 0, 0] > 0
            else:
                pd = (H[:, 0, 0] > 0) & (np.linalg.det(H) > 0)
            damp = 1e-9 * np.trace(G, axis1=1, axis2=2) + 1e-300
            H = np.where(pd[:, None, None], H, G + damp[:, None, None] * np.eye(p))
            # active set: a clamped parameter at its bound whose gradient points outwards
            at_lo = ~per & (ua <= lo) & (g > 0)
            at_hi = ~per & (ua >= hi) & (g < 0)
            fixed = at_lo | at_hi
            g = np.where(fixed, 0.0, g)
            for k in range(p):
                H[fixed[:, k], k, :] = 0
                H[fixed[:, k], :, k] = 0
                H[fixed[:, k], k, k] = 1
            step = -np.linalg.solve(H, g[..., None])[..., 0]
            step = np.where(np.isfinite(step), step, 0.0)
            # backtracking on the squared distance
            f0 = _dot(r, r)
            alpha = np.ones(act.size)
            un = _wrap(ua + step, lo, hi, per)
            for _ in range(30):
                xn = self.evaluate(un)
                fn = _dot(xn - qa, xn - qa)
                worse = fn > f0 * (1 + 1e-15) + 1e-300
                if not np.any(worse):
                    break
                alpha[worse] *= 0.5
                un[worse] = _wrap(ua[worse] + alpha[worse, None] * step[worse], lo, hi, per)
            moved = np.abs(un - ua)
            moved = np.minimum(moved, np.where(per, (hi - lo) - moved, np.inf))
            u[act] = un
            done = np.all(moved <= tol, axis=1) | ~np.any(np.abs(g) > 0, axis=1)
            act = act[~done]
        return u

    def closest_params(self, query: Array) -> Array:
        """Parameters (N, p) of the closest model points to ``query`` (N, dim)."""
        self._seeds()
        q = np.asarray(query, dtype=np.float64)
        _, i = self._seed_tree.query(q, k=1)
        return self._newton(q, self._seed_u[i].copy())

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        qd = q[:, :self.dim]
        u = self.closest_params(qd)
        x = self.evaluate(u)
        p3 = _pad3(x)
        return ClosestPoints(p3, self._normals_at(u, q, p3), np.linalg.norm(q - p3, axis=1),
                             np.full(q.shape[0], -1, dtype=np.intp), params=u)

    def sample_points(self, spacing: float) -> Array:
        return _pad3(self.grid_samples(spacing))

    def bounds(self) -> Tuple[Array, Array]:
        x = _pad3(self._grid_points([512] if self.nparams == 1 else [96, 96])[1])
        return x.min(axis=0), x.max(axis=0)


class ParametricCurve(_ParametricModel):
    """
    A parametric curve ``x(u)``, u in ``domain`` = (lo, hi), in 2D or 3D (B&M Sec. III.D).

    ``x(u)`` maps (N,) to (N, dim); ``dx(u)`` is dx/du (N, dim); ``d2x`` is optional (central
    differences of ``dx`` otherwise). ``periodic`` wraps u (a closed curve), otherwise u is
    clamped to the domain so endpoints can be closest. Normals: for 2D the in-plane normal
    ``(t_y, -t_x)`` of the unit tangent t (outward for a counter-clockwise closed curve); for 3D
    the unit vector from the closest point to the query (zero on the curve).
    """

    nparams = 1

    def __init__(self, x: Callable, dx: Callable, domain=(0.0, 1.0), periodic: bool = False,
                 d2x: Optional[Callable] = None, dim: Optional[int] = None,
                 grid: Optional[int] = None, name: str = 'parametric_curve') -> None:
        if dim is None:
            dim = int(np.asarray(x(np.array([float(np.mean(domain))]))).shape[-1])
        super().__init__(x, dx, domain, periodic, d2x, dim,
                         None if grid is None else (grid,), name)

    def _normals_at(self, u: Array, q: Array, p3: Array) -> Array:
        if self.dim == 3:
            return _towards(q, p3, self.scale)
        t, _ = _unit(self._derivs(u)[0])
        return _pad3(np.stack([t[:, 1], -t[:, 0]], axis=1))

    @staticmethod
    def circle(center=(0, 0), radius: float = 1.0) -> 'ParametricCurve':
        c, r = _vec(center, 2, 'center'), _positive(radius, 'radius')
        return ParametricCurve(
            lambda u: c + r * np.stack([np.cos(u), np.sin(u)], axis=1),
            lambda u: r * np.stack([-np.sin(u), np.cos(u)], axis=1),
            (0.0, 2 * np.pi), periodic=True,
            d2x=lambda u: -r * np.stack([np.cos(u), np.sin(u)], axis=1), dim=2, name='circle')

    @staticmethod
    def ellipse(center=(0, 0), radii=(1.0, 0.5), angle: float = 0.0) -> 'ParametricCurve':
        c, a = _vec(center, 2, 'center'), _vec(radii, 2, 'radii')
        if np.any(a <= 0):
            raise ValueError(f'ellipse radii must be > 0, got {a}')
        ca, sa = np.cos(angle), np.sin(angle)
        R = np.array([[ca, -sa], [sa, ca]])
        return ParametricCurve(
            lambda u: c + np.stack([a[0] * np.cos(u), a[1] * np.sin(u)], axis=1) @ R.T,
            lambda u: np.stack([-a[0] * np.sin(u), a[1] * np.cos(u)], axis=1) @ R.T,
            (0.0, 2 * np.pi), periodic=True,
            d2x=lambda u: -np.stack([a[0] * np.cos(u), a[1] * np.sin(u)], axis=1) @ R.T,
            dim=2, name='ellipse')

    @staticmethod
    def helix(center=(0, 0, 0), radius: float = 1.0, pitch: float = 0.5, turns: float = 2.0
              ) -> 'ParametricCurve':
        """Helix about z: ``c + (r cos u, r sin u, pitch u / 2 pi)``, u in [0, 2 pi turns]."""
        c, r = _vec(center, 3, 'center'), _positive(radius, 'radius')
        k = float(pitch) / (2 * np.pi)
        return ParametricCurve(
            lambda u: c + np.stack([r * np.cos(u), r * np.sin(u), k * u], axis=1),
            lambda u: np.stack([-r * np.sin(u), r * np.cos(u), np.full_like(u, k)], axis=1),
            (0.0, 2 * np.pi * _positive(turns, 'turns')),
            d2x=lambda u: np.stack([-r * np.cos(u), -r * np.sin(u), np.zeros_like(u)], axis=1),
            dim=3, name='helix')


class ParametricSurface(_ParametricModel):
    """
    A parametric surface ``x(u, v)`` on a rectangular domain (Besl & McKay Sec. III.E).

    ``x(u, v)`` maps two (N,) arrays to (N, 3); ``dx(u, v)`` returns the pair (x_u, x_v);
    ``d2x(u, v)`` the triple (x_uu, x_uv, x_vv), optional. ``domain`` is ((u0, u1), (v0, v1));
    ``periodic`` a pair of flags. Normals are ``x_u x x_v`` normalised (near a degenerate point
    such as a sphere's pole, the direction to the query, or the normal just beside it).
    """

    nparams = 2

    def __init__(self, x: Callable, dx: Callable, domain=((0.0, 1.0), (0.0, 1.0)),
                 periodic=(False, False), d2x: Optional[Callable] = None,
                 grid: Optional[Tuple[int, int]] = None, name: str = 'parametric_surface'
                 ) -> None:
        super().__init__(x, dx, domain, periodic, d2x, 3, grid, name)

    def _normals_at(self, u: Array, q: Array, p3: Array) -> Array:
        xu, xv = self._derivs(u)
        cross = np.cross(xu, xv)
        n, norm = _unit(cross)
        scale = np.linalg.norm(xu, axis=1) * np.linalg.norm(xv, axis=1)
        bad = ~(norm > 1e-9 * np.maximum(scale, 1e-300)) | (scale == 0)
        if np.any(bad):
            to_q, dq = _unit(q[bad] - p3[bad])
            nudged = _wrap(u[bad] + 1e-4 * (self.hi - self.lo) * np.sign(
                0.5 * (self.lo + self.hi) - u[bad] + 1e-300), self.lo, self.hi, self.periodic)
            xu2, xv2 = self._derivs(nudged)
            n2 = _unit(np.cross(xu2, xv2))[0]
            n2 = np.where((_dot(n2, to_q) < 0)[:, None] & (dq > 0)[:, None], -n2, n2)
            n[bad] = np.where((dq > 1e-12 * self.scale)[:, None],
                              np.sign(_dot(to_q, n2) + 1e-300)[:, None] * to_q, n2)
        return n

    @staticmethod
    def plane(point=(0, 0, 0), normal=(0, 0, 1), size: float = 1.0) -> 'ParametricSurface':
        """Square patch of side ``size`` centred at ``point``."""
        p, R = _vec(point, 3, 'point'), _frame_from_axis(normal)
        e1, e2 = R[:, 0], R[:, 1]
        h = 0.5 * _positive(size, 'size')
        return ParametricSurface(
            lambda u, v: p + u[:, None] * e1 + v[:, None] * e2,
            lambda u, v: (np.broadcast_to(e1, (len(u), 3)), np.broadcast_to(e2, (len(u), 3))),
            ((-h, h), (-h, h)),
            d2x=lambda u, v: (np.zeros((len(u), 3)),) * 3, grid=(32, 32), name='plane')

    @staticmethod
    def sphere(center=(0, 0, 0), radius: float = 1.0) -> 'ParametricSurface':
        """Longitude u in [0, 2 pi) (periodic), latitude v in [-pi/2, pi/2]."""
        c, r = _vec(center, 3, 'center'), _positive(radius, 'radius')

        def x(u, v):
            return c + r * np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)

        def dx(u, v):
            return (r * np.stack([-np.cos(v) * np.sin(u), np.cos(v) * np.cos(u),
                                  np.zeros_like(u)], 1),
                    r * np.stack([-np.sin(v) * np.cos(u), -np.sin(v) * np.sin(u), np.cos(v)], 1))

        def d2x(u, v):
            return (r * np.stack([-np.cos(v) * np.cos(u), -np.cos(v) * np.sin(u),
                                  np.zeros_like(u)], 1),
                    r * np.stack([np.sin(v) * np.sin(u), -np.sin(v) * np.cos(u),
                                  np.zeros_like(u)], 1),
                    r * np.stack([-np.cos(v) * np.cos(u), -np.cos(v) * np.sin(u), -np.sin(v)], 1))
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (-np.pi / 2, np.pi / 2)),
                                 periodic=(True, False), d2x=d2x, grid=(128, 65), name='sphere')

    @staticmethod
    def cylinder(center=(0, 0, 0), axis=(0, 0, 1), radius: float = 1.0, height: float = 2.0
                 ) -> 'ParametricSurface':
        """Lateral surface of height ``height`` centred at ``center``: angle u, axial v."""
        c, R = _vec(center, 3, 'center'), _frame_from_axis(axis)
        r, h = _positive(radius, 'radius'), 0.5 * _positive(height, 'height')
        e1, e2, a = R[:, 0], R[:, 1], R[:, 2]

        def x(u, v):
            return c + r * (np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2) + v[:, None] * a

        def dx(u, v):
            return (r * (-np.sin(u)[:, None] * e1 + np.cos(u)[:, None] * e2),
                    np.broadcast_to(a, (len(u), 3)))

        def d2x(u, v):
            z = np.zeros((len(u), 3))
            return (-r * (np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2), z, z)
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (-h, h)), periodic=(True, False),
                                 d2x=d2x, grid=(128, 64), name='cylinder')

    @staticmethod
    def torus(center=(0, 0, 0), axis=(0, 0, 1), major_radius: float = 1.0,
              minor_radius: float = 0.25) -> 'ParametricSurface':
        """Torus: u around the axis, v around the tube, both periodic."""
        c, Rm = _vec(center, 3, 'center'), _frame_from_axis(axis)
        R0, r0 = _positive(major_radius, 'major_radius'), _positive(minor_radius, 'minor_radius')
        e1, e2, a = Rm[:, 0], Rm[:, 1], Rm[:, 2]

        def radial(u):
            return np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2

        def tangent(u):
            return -np.sin(u)[:, None] * e1 + np.cos(u)[:, None] * e2

        def x(u, v):
            return c + (R0 + r0 * np.cos(v))[:, None] * radial(u) + (r0 * np.sin(v))[:, None] * a

        def dx(u, v):
            return ((R0 + r0 * np.cos(v))[:, None] * tangent(u),
                    (-r0 * np.sin(v))[:, None] * radial(u) + (r0 * np.cos(v))[:, None] * a)

        def d2x(u, v):
            return (-(R0 + r0 * np.cos(v))[:, None] * radial(u),
                    (-r0 * np.sin(v))[:, None] * tangent(u),
                    (-r0 * np.cos(v))[:, None] * radial(u) - (r0 * np.sin(v))[:, None] * a)
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (0, 2 * np.pi)),
                                 periodic=(True, True), d2x=d2x, grid=(128, 48), name='torus')

    @staticmethod
    def ellipsoid(center=(0, 0, 0), radii=(1.0, 0.7, 0.5), rotation=None, rotvec=None
                  ) -> 'ParametricSurface':
        c, R = _vec(center, 3, 'center'), _rotation(rotation, rotvec)
        a = _vec(radii, 3, 'radii')
        if np.any(a <= 0):
            raise ValueError(f'ellipsoid radii must be > 0, got {a}')
        A = R * a          # columns scaled: x = c + R diag(a) s(u, v)

        def x(u, v):
            return c + np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1) @ A.T

        def dx(u, v):
            return (np.stack([-np.cos(v) * np.sin(u), np.cos(v) * np.cos(u),
                              np.zeros_like(u)], 1) @ A.T,
                    np.stack([-np.sin(v) * np.cos(u), -np.sin(v) * np.sin(u), np.cos(v)], 1) @ A.T)
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (-np.pi / 2, np.pi / 2)),
                                 periodic=(True, False), grid=(160, 81), name='ellipsoid')


# ------------------------------------------------------------------------------------------
# Primitive factory and spec strings
# ------------------------------------------------------------------------------------------

_VECTOR_PARAMS = {'center', 'point', 'normal', 'axis', 'radii', 'rotvec'}
_FORMS: Dict[str, Dict[str, Callable[..., Model]]] = {
    'plane': {'implicit': ImplicitSurface.plane, 'parametric': ParametricSurface.plane},
    'sphere': {'implicit': ImplicitSurface.sphere, 'parametric': ParametricSurface.sphere},
    'cylinder': {'implicit': ImplicitSurface.cylinder, 'parametric': ParametricSurface.cylinder},
    'torus': {'implicit': ImplicitSurface.torus, 'parametric': ParametricSurface.torus},
    'ellipsoid': {'implicit': ImplicitSurface.ellipsoid,
                  'parametric': ParametricSurface.ellipsoid},
    'superquadric': {'implicit': ImplicitSurface.superquadric},
    'circle': {'implicit': ImplicitCurve.circle, 'parametric': ParametricCurve.circle},
    'ellipse': {'implicit': ImplicitCurve.ellipse, 'parametric': ParametricCurve.ellipse},
    'helix': {'parametric': ParametricCurve.helix},
}
PRIMITIVES: List[str] = list(_FORMS)


def primitive(name: str, form: Optional[str] = None, **params) -> Model:
    """
    Build a named analytic primitive.

    ``name`` is one of :data:`PRIMITIVES`; ``form`` is 'implicit' (the default where it
    exists) or 'parametric'; ``params`` are the keyword arguments of the constructor, e.g.
    ``primitive('sphere', center=(0, 0, 0), radius=0.5)``.
    """
    key = str(name).strip().lower()
    if key not in _FORMS:
        raise ValueError(f'unknown primitive {name!r}; known: {", ".join(PRIMITIVES)}')
    forms = _FORMS[key]
    if form is None:
        form = 'implicit' if 'implicit' in forms else 'parametric'
    if form not in forms:
        raise ValueError(f'primitive {key!r} has no {form!r} form; it has: '
                         f'{", ".join(forms)}')
    ctor = forms[form]
    import inspect
    accepted = set(inspect.signature(ctor).parameters)
    unknown = set(params) - accepted
    if unknown:
        raise ValueError(f'primitive {key!r} ({form}) has no parameter(s) '
                         f'{", ".join(sorted(unknown))}; known: {", ".join(sorted(accepted))}')
    return ctor(**params)


def is_primitive_spec(text: str) -> bool:
    """
    Tell whether ``text`` is a primitive spec.

    True when it looks like ``name`` or ``name:key=value,...`` of a known primitive.
    """
    head = str(text).split(':', 1)[0].strip().lower()
    return head in _FORMS and ('/' not in str(text)) and ('\\' not in str(text))


def parse_primitive_spec(spec: str) -> Model:
    """
    Build a primitive from ``'name:key=value,key=v1;v2;v3,...'``.

    Vectors separate components by ';' (or spaces); ``form=parametric`` selects the parametric
    form. Example: ``'sphere:radius=0.5,center=0;0;0'``, ``'torus:major_radius=1,
    minor_radius=0.2,axis=0;0;1'``.
    """
    text = str(spec).strip()
    name, _, rest = text.partition(':')
    name = name.strip().lower()
    if name not in _FORMS:
        raise ValueError(f'unknown primitive {name!r} in spec {spec!r}; known: '
                         f'{", ".join(PRIMITIVES)}')
    params: Dict[str, object] = {}
    form = None
    for item in filter(None, (s.strip() for s in rest.split(','))):
        key, eq, value = item.partition('=')
        key, value = key.strip().lower(), value.strip()
        if not eq or not key or not value:
            raise ValueError(f'bad item {item!r} in primitive spec {spec!r}; expected key=value')
        if key == 'form':
            form = value.lower()
            continue
        parts = [p for p in value.replace(';', ' ').split() if p]
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f'bad value {value!r} for {key!r} in primitive spec {spec!r}: '
                             'expected numbers') from None
        if key in _VECTOR_PARAMS:
            params[key] = np.array(numbers)
        elif len(numbers) == 1:
            params[key] = numbers[0]
        else:
            raise ValueError(f'{key!r} in primitive spec {spec!r} takes one number, '
                             f'got {value!r}')
    return primitive(name, form=form, **params)
