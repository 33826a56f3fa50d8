"""
Stage 2 of Rusinkiewicz-Levoy (2001): pairing source points with the target.

A :class:`TargetLevel` holds what is expensive to build once per target and schedule level
(k-d tree, normals, curvature, covariances, a range image); matchers are cheap value objects
that all take the same arguments, whether or not they use the source's normals and
curvature.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from .geometry import (estimate_features, LocalFeatures, plane_covariances, query_workers,
                       regularized_covariances)
from .registry import check_range, Registry
from .types import ConfigError, Correspondences, FloatArray, Normals, Points
from .voxel_hash import grid_of, knn_rows, VoxelHashGrid

#: targets below this many points answer gated queries from the k-d tree
GRID_MIN_POINTS = 2000
#: a gated-query grid whose fullest voxel would hold more points than this is not built
GRID_MAX_PER_VOXEL = 128


class TargetLevel:
    """
    One schedule level of a registration target: search structures and surface features.

    ``points`` is the (possibly down-sampled) target cloud at this level. When the target is an
    analytic or mesh model (``model``), closest-point queries go to the model itself
    (exact), and ``points`` is a dense sampling of it used by the other matchers.
    """

    def __init__(self, points: Points, k_neighbors: int = 15, covariance_epsilon: float = 1e-3,
                 model: Any = None, organized_shape: Optional[Tuple[int, int]] = None,
                 viewpoint: Optional[FloatArray] = None,
                 normals: Optional[Normals] = None,
                 features: Optional[LocalFeatures] = None, index: Any = None,
                 ensure_features: Optional[Callable[[Optional[np.ndarray]], None]] = None
                 ) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        # given ``features`` whose rows are computed on demand (a map's, lazily):
        # ensure_features(rows) fills the given rows (None: all) before they are read
        self._ensure = ensure_features
        self.model = model
        self.k_neighbors = k_neighbors
        self.covariance_epsilon = covariance_epsilon
        self.organized_shape = organized_shape
        self.viewpoint = viewpoint
        self.index = index
        self._grid: Any = None          # the gated-query grid (_bounded); False: not worth it
        self._tree: Optional[cKDTree] = None
        self._features: Optional[LocalFeatures] = features
        self._given_normals = normals
        self._cov: Optional[FloatArray] = None
        self._boundary: Optional[np.ndarray] = None
        self.cache: Dict[str, Any] = {}

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def tree(self) -> Optional[cKDTree]:
        """Return a k-d tree over :attr:`points`, built on first use (None for no points)."""
        if self._tree is None and len(self.points):
            self._tree = cKDTree(self.points)
        return self._tree

    def nearest(self, queries: Points, max_distance: float) -> Tuple[FloatArray, np.ndarray]:
        """
        Distance and row of each query's closest target point within ``max_distance``.

        Missing neighbours have distance inf. A given ``index`` (an object with
        ``nearest(queries, max_distance)`` over exactly :attr:`points`, e.g. a map's
        :class:`~rangereg_ros.core.voxel_hash.VoxelHashGrid`) answers bounded queries;
        otherwise the k-d tree does.
        """
        if self.index is not None and np.isfinite(max_distance):
            return self.index.nearest(queries, max_distance)
        if np.isfinite(max_distance) and max_distance > 0:
            grid = self._bounded(max_distance)
            if grid is not None:
                return grid.nearest(queries, max_distance)
        bound = max_distance if np.isfinite(max_distance) else np.inf
        return self.tree.query(queries, k=1, distance_upper_bound=bound,
                               workers=query_workers(len(queries)))

    def _bounded(self, radius: float) -> Optional[VoxelHashGrid]:
        """
        Return a voxel hash grid over :attr:`points`, edge near ``radius`` (None: not worth it).

        A gated query then visits the query's voxel and, nearest first, only those of its 26
        neighbours the best distance so far still reaches (exact, on both cores), instead of
        descending a k-d tree. Rebuilt when the gate leaves [edge / 2, 2 edge]; every point
        is kept (the per-voxel capacity is the fullest voxel's count), and a target whose
        fullest voxel holds more than ``GRID_MAX_PER_VOXEL`` points keeps the tree.
        """
        n = len(self.points)
        if n < GRID_MIN_POINTS:
            return None
        g = self._grid
        if g is False:
            return None
        if g is not None and 0.5 * g.edge <= radius <= 2.0 * g.edge:
            return g
        g = grid_of(self.points, radius, GRID_MAX_PER_VOXEL)
        # None: too clustered at this gate, the tree answers
        self._grid = False if g is None else g
        return g

    def covariances_at(self, rows: np.ndarray, normals: Optional[Normals] = None
                       ) -> FloatArray:
        """
        Return the GICP covariances of the given rows (computed for those rows only).

        ``normals``: :meth:`normals_at` of the same rows, when the caller has them already.
        """
        if self._cov is not None:
            return self._cov[rows]
        return plane_covariances(self.normals_at(rows) if normals is None else normals,
                                 self.covariance_epsilon)

    def normals_at(self, rows: np.ndarray) -> Normals:
        """Return the normals of the given rows (any index array shape)."""
        if self._given_normals is not None:
            return self._given_normals[rows]
        return self._feature_rows(rows).normals[rows]

    def curvature_at(self, rows: np.ndarray) -> FloatArray:
        """Return the curvature of the given rows (any index array shape)."""
        return self._feature_rows(rows).curvature[rows]

    def _feature_rows(self, rows: np.ndarray) -> LocalFeatures:
        """Return the features, the given rows filled (lazily given ones: only those)."""
        if self._ensure is not None and self._features is not None:
            self._ensure(rows)
            return self._features
        return self.features

    def _grid_neighbours(self) -> Optional[np.ndarray]:
        """
        Each point's k nearest rows from the gated-query grid, if one is built (else None).

        Saves the k-d tree's build and most of its query time (:func:`knn_rows`: exact but
        for the order of distance ties; the tree is built only for rows it cannot answer).
        """
        g = self._grid
        if not isinstance(g, VoxelHashGrid) or self.k_neighbors > len(self):
            return None
        return knn_rows(g, self.points, self.k_neighbors, lambda: self.tree)

    @property
    def features(self) -> LocalFeatures:
        if self._ensure is not None and self._features is not None:
            self._ensure(None)                 # a whole-array read: every row
        if self._features is None:
            nb = self._grid_neighbours()
            self._features = estimate_features(self.points, self.k_neighbors,
                                               self.tree if nb is None else None,
                                               self.viewpoint, neighbours=nb)
            if self._given_normals is not None:
                self._features.normals = self._given_normals
        return self._features

    @property
    def normals(self) -> Normals:
        if self._given_normals is not None:
            return self._given_normals
        return self.features.normals

    @property
    def curvature(self) -> FloatArray:
        return self.features.curvature

    @property
    def covariances(self) -> FloatArray:
        if self._cov is None:
            self._cov = regularized_covariances(self.features, self.covariance_epsilon)
        return self._cov

    @property
    def boundary(self) -> np.ndarray:
        """
        Points on the border of the sampled surface (Turk and Levoy 1994).

        A point is on the border when the centroid of its neighbours, projected into the
        tangent plane, lies far from it compared to the neighbourhood radius.
        """
        if self._boundary is None:
            if self.model is not None and hasattr(self.model, 'boundary_mask'):
                self._boundary = self.model.boundary_mask(self.points)
            else:
                k = min(self.k_neighbors, len(self))
                dist, idx = self.tree.query(self.points, k=k, workers=query_workers(len(self), k))
                off = self.points[idx].mean(axis=1) - self.points
                nrm = self.normals
                off -= np.einsum('ij,ij->i', off, nrm)[:, None] * nrm
                radius = np.maximum(dist[:, -1], 1e-12)
                self._boundary = np.linalg.norm(off, axis=1) > 0.33 * radius
        return self._boundary


class Matcher:
    """
    A matching variant: the stage's interface and the defaults of its capabilities.

    Every matcher is called with all the per-point source arrays the loop has
    (``source_normals``, ``source_curvature``: None unless some stage needs them);
    ``needs_source_normals`` asks the loop to compute them (normals and curvature come
    from one PCA). ``max_distance`` [m] bounds the search (``np.inf``: unbounded).
    """

    name: str
    needs_source_normals = False

    def __post_init__(self) -> None:
        check_range(f'matching.{self.name}', self)

    def __call__(self, source: Points, target: TargetLevel, max_distance: float,
                 source_normals: Optional[Normals] = None,
                 source_curvature: Optional[FloatArray] = None) -> Correspondences:
        raise NotImplementedError


MATCHERS: Registry[Matcher] = Registry('matching')


def pair_up(src_idx, tgt_idx, source, target: TargetLevel, tgt_points=None,
            tgt_normals=None, distances=None) -> Correspondences:
    """
    Pair ``source[src_idx]`` with ``tgt_points`` (default: the target's rows ``tgt_idx``).

    ``distances`` default to the pairs' Euclidean ones. The matchers' one constructor of
    their result, and the loop's for re-evaluating pairs at a new pose.
    """
    sp = source[src_idx]
    tp = target.points[tgt_idx] if tgt_points is None else tgt_points
    d = np.linalg.norm(sp - tp, axis=1) if distances is None else distances
    return Correspondences(source_idx=src_idx, target_idx=tgt_idx, source_points=sp,
                           target_points=tp, distances=d, target_normals=tgt_normals)


def _candidates(source: Points, target: TargetLevel, k: int, max_distance: float):
    """Find the k nearest target points within the gate: (distances, indices, valid), (N, k)."""
    k = min(k, len(target))
    bound = max_distance if np.isfinite(max_distance) else np.inf
    d, j = target.tree.query(source, k=k, distance_upper_bound=bound,
                             workers=query_workers(len(source), k))
    d, j = d.reshape(len(source), k), j.reshape(len(source), k)
    valid = np.isfinite(d)
    return d, np.where(valid, j, 0), valid


@MATCHERS.register('closest_point')
@dataclass(frozen=True)
class ClosestPointMatcher(Matcher):
    """
    The closest target point (Besl and McKay 1992), by k-d tree (Zhang 1994).

    For mesh and analytic targets the exact closest point on the model is used.
    """

    def __call__(self, source, target, max_distance, source_normals=None,
                 source_curvature=None):
        if target.model is not None:
            cp = target.model.closest_points(source)
            keep = np.flatnonzero(cp.distances <= max_distance)
            c = pair_up(keep, cp.index[keep], source, target, cp.points[keep], cp.normals[keep])
            return c
        d, j = target.nearest(source, max_distance)
        keep = np.flatnonzero(np.isfinite(d))
        return pair_up(keep, j[keep], source, target, distances=d[keep])


@MATCHERS.register('normal_shooting')
@dataclass(frozen=True)
class NormalShootingMatcher(Matcher):
    """
    Normal shooting (Chen and Medioni 1992).

    Pairs each source point with the target point nearest the line through the source point
    along its normal, among its ``k`` nearest target points.
    """

    k: int = field(default=10, metadata={'doc': 'candidates per source point', 'range': (1, 100)})
    needs_source_normals = True

    def __call__(self, source, target, max_distance, source_normals=None,
                 source_curvature=None):
        d, jj, valid = _candidates(source, target, self.k, max_distance)
        off = target.points[jj] - source[:, None, :]
        along = np.einsum('nkj,nj->nk', off, source_normals)
        perp_sq = np.einsum('nkj,nkj->nk', off, off) - along**2
        perp_sq[~valid] = np.inf
        best = np.argmin(perp_sq, axis=1)
        keep = np.flatnonzero(valid[np.arange(len(source)), best])
        return pair_up(keep, jj[keep, best[keep]], source, target)


@MATCHERS.register('projection')
@dataclass(frozen=True)
class ProjectionMatcher(Matcher):
    """
    Reverse calibration (Blais and Levine 1995): pairing through the target's range image.

    Each source point is projected into the target's range image and paired with the point
    stored in that pixel.

    ``camera`` chooses the projection: ``spherical`` (spinning LiDAR, azimuth/elevation
    pixels), ``pinhole`` (intrinsics ``fx fy cx cy``) or ``organized`` (the target cloud's
    own row/column grid, which needs an organized target). ``window`` searches a small
    neighbourhood of the pixel for the nearest stored point.
    """

    camera: str = field(default='spherical', metadata={
        'doc': 'spherical | pinhole | organized',
        'choices': ('spherical', 'pinhole', 'organized')})
    width: int = field(default=1024, metadata={'doc': 'range-image columns', 'range': (4, None)})
    height: int = field(default=64, metadata={'doc': 'range-image rows', 'range': (1, None)})
    fx: float = field(default=525.0, metadata={'doc': 'pinhole focal length x [px]'})
    fy: float = field(default=525.0, metadata={'doc': 'pinhole focal length y [px]'})
    cx: float = field(default=319.5, metadata={'doc': 'pinhole principal point x [px]'})
    cy: float = field(default=239.5, metadata={'doc': 'pinhole principal point y [px]'})
    window: int = field(default=1, metadata={'doc': 'half-size of the pixel search window',
                                             'range': (0, 10)})

    def _pixels(self, pts: Points, target: TargetLevel, image_key: str):
        if self.camera == 'pinhole':
            z = pts[:, 2]
            with np.errstate(divide='ignore', invalid='ignore'):
                u = np.round(self.fx * pts[:, 0] / z + self.cx)
                v = np.round(self.fy * pts[:, 1] / z + self.cy)
            ok = (z > 0) & np.isfinite(u) & np.isfinite(v)
            return u, v, ok, self.width, self.height
        if self.camera == 'organized':
            raise RuntimeError('unreachable')
        rng = np.linalg.norm(pts, axis=1)
        az = np.arctan2(pts[:, 1], pts[:, 0])
        el = np.arcsin(np.clip(pts[:, 2] / np.maximum(rng, 1e-12), -1, 1))
        lo, hi = target.cache[image_key + ':el']
        u = np.floor((az + np.pi) / (2 * np.pi) * self.width) % self.width
        v = np.round((el - lo) / max(hi - lo, 1e-9) * (self.height - 1))
        return u, v, rng > 0, self.width, self.height

    def _image(self, target: TargetLevel) -> Tuple[np.ndarray, int, int]:
        key = f'range_image:{self.camera}:{self.width}x{self.height}:{self.fx},{self.fy},' \
              f'{self.cx},{self.cy}'
        if key in target.cache:
            return target.cache[key]
        if self.camera == 'organized':
            if target.organized_shape is None:
                raise ConfigError('matching.projection.camera organized needs an organized '
                                  'target (height x width grid)')
            h, w = target.organized_shape
            img = np.arange(h * w).reshape(h, w)
            target.cache[key] = (img, w, h)
            return target.cache[key]
        if self.camera == 'spherical':
            p = target.points
            el = np.arcsin(np.clip(p[:, 2] / np.maximum(np.linalg.norm(p, axis=1), 1e-12), -1, 1))
            target.cache[key + ':el'] = (float(el.min()), float(el.max()))
        u, v, ok, w, h = self._pixels(target.points, target, key)
        img = -np.ones((h, w), dtype=np.intp)
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.flatnonzero(ok)
        # Nearest point wins a pixel: write far points first so near ones overwrite them.
        order = idx[np.argsort(-np.linalg.norm(target.points[idx], axis=1))]
        img[v[order].astype(int), u[order].astype(int)] = order
        target.cache[key] = (img, w, h)
        return target.cache[key]

    def __call__(self, source, target, max_distance, source_normals=None,
                 source_curvature=None):
        img, w, h = self._image(target)
        if self.camera == 'organized':
            # Pixel of a source point = pixel of its nearest target point's grid cell.
            _, j = target.tree.query(source, k=1, workers=query_workers(len(source)))
            u, v = (j % w).astype(float), (j // w).astype(float)
            ok = np.ones(len(source), dtype=bool)
        else:
            key = f'range_image:{self.camera}:{self.width}x{self.height}:{self.fx},' \
                  f'{self.fy},{self.cx},{self.cy}'
            u, v, ok, _, _ = self._pixels(source, target, key)
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        best_d = np.full(len(source), np.inf)
        best_j = np.full(len(source), -1, dtype=np.intp)
        ui = np.where(ok, u, 0).astype(int)
        vi = np.where(ok, v, 0).astype(int)
        for dv in range(-self.window, self.window + 1):
            for du in range(-self.window, self.window + 1):
                vv = np.clip(vi + dv, 0, h - 1)
                uu = (ui + du) % w if self.camera == 'spherical' else np.clip(ui + du, 0, w - 1)
                j = img[vv, uu]
                valid = ok & (j >= 0)
                dd = np.full(len(source), np.inf)
                dd[valid] = np.linalg.norm(source[valid] - target.points[j[valid]], axis=1)
                better = dd < best_d
                best_d[better] = dd[better]
                best_j[better] = j[better]
        keep = np.flatnonzero(best_d <= max_distance)
        return pair_up(keep, best_j[keep], source, target)


@MATCHERS.register('compatible')
@dataclass(frozen=True)
class CompatibleMatcher(Matcher):
    """
    Matching using invariants (Pulli 1999; Sharp, Lee and Wehe 2002).

    Pairs each source point with the closest of its ``k`` nearest target points whose normal
    and curvature agree with the source point's (Sharp, Lee and Wehe 2002 use curvature and
    other invariants to restrict candidates).
    """

    k: int = field(default=8, metadata={'doc': 'candidates per source point', 'range': (1, 100)})
    max_normal_angle: float = field(default=0.785, metadata={
        'doc': 'largest normal angle between compatible points [rad]', 'range': (0.0, 3.1416)})
    max_curvature_difference: float = field(default=0.05, metadata={
        'doc': 'largest surface-variation difference', 'range': (0.0, 1.0)})
    needs_source_normals = True

    def __call__(self, source, target, max_distance, source_normals=None,
                 source_curvature=None):
        d, jj, valid = _candidates(source, target, self.k, max_distance)
        cos = np.abs(np.einsum('nkj,nj->nk', target.normals_at(jj), source_normals))
        valid &= cos >= np.cos(self.max_normal_angle)
        if source_curvature is not None:
            valid &= (np.abs(target.curvature_at(jj) - source_curvature[:, None])
                      <= self.max_curvature_difference)
        d = np.where(valid, d, np.inf)
        best = np.argmin(d, axis=1)
        keep = np.flatnonzero(np.isfinite(d[np.arange(len(source)), best]))
        return pair_up(keep, jj[keep, best[keep]], source, target)
