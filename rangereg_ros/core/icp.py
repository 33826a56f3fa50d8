"""
The ICP loop (Besl and McKay 1992) over the six Rusinkiewicz-Levoy (2001) stages.

``Registration`` composes one variant per stage from a :class:`RegistrationConfig`;
``prepare_target`` builds the target's search structures once, as a :class:`PreparedTarget`
of one :class:`~.matching.TargetLevel` per schedule level, and ``register`` runs
select -> match -> reject -> weight -> minimise until convergence, coarse to fine over
``schedule.scales``. The loop reads only what the variants declare (``Sampler.dense`` and
``hierarchical``, ``needs_source_normals``, ``Rejector.gate``, ``Solver.supports``), never
their names, so a new variant is one class in its stage's module.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import time
from typing import Any, Dict, List, Optional

import numpy as np
from scipy.spatial import cKDTree

from .config import load_config, RegistrationConfig
from .geometry import (estimate_features, LocalFeatures, orthonormalize, plane_covariances,
                       project_planar, regularized_covariances, rotate_covariances,
                       rotate_vectors, rotation_angle, transform_points)
from .matching import pair_up, TargetLevel
from .metrics import METRICS
from .models import PointSet
from .rejection import RejectionContext
from .solvers import PLANAR_IDX, SOLVERS
from .types import as_points, Correspondences, FloatArray, RegistrationError, Transform
from .voxel_hash import grid_of, knn_rows


@dataclass(frozen=True)
class Degeneracy:
    """
    Conditioning of the final normal equations.

    Rotation is scaled by the source's RMS radius so that all six (or three) directions
    are in metres; ``weak_directions`` are the unit twists (rx, ry, rz, tx, ty, tz) whose
    eigenvalue is below ``1e-2`` of the largest (Gelfand et al. 2003; Zhang, Kaess and
    Singh 2016 call such directions degenerate).
    """

    condition_number: float
    eigenvalues: FloatArray
    weak_directions: FloatArray
    degenerate: bool

    def as_dict(self) -> Dict[str, Any]:
        return {'condition_number': self.condition_number,
                'eigenvalues': self.eigenvalues.tolist(),
                'weak_directions': self.weak_directions.tolist(), 'degenerate': self.degenerate}


# Longest limit cycle the loop detects: with the correspondences switching between a few
# sets at the solution, Gauss-Newton steps can cycle with a period of 2-4 iterations, each
# step above the tolerances, until max_iterations (seen on bunny pairs that do not overlap
# enough: period 4, 2e-5 rad steps, 50 iterations).
_CYCLE = 4


def _revisited(T: Transform, recent: List[Transform], t_tol: float, r_tol: float) -> bool:
    """Whether ``T`` is within the tolerances of one of the poses of the last iterations."""
    for P in recent[:-1]:          # the previous pose is the ordinary step test
        D = np.linalg.solve(P, T)
        if np.linalg.norm(D[:3, 3]) < t_tol and rotation_angle(D[:3, :3]) < r_tol:
            return True
    return False


def _sample_neighbours(pts: FloatArray, k: int, spacing: float) -> Optional[np.ndarray]:
    """
    Each sample's k nearest samples from a voxel hash grid of edge 4 x ``spacing`` (or None).

    A voxel sampler keeps about one point per ``spacing``, so the k = 10-20 neighbours of a
    surface sample lie within about two spacings: the grid answers most rows from the 27
    voxels around them, exactly (:func:`~.voxel_hash.knn_rows`). The search's cost is mostly
    its voxel lookups, so coarse voxels pay: with 4 spacings (at most 5^3 samples a voxel,
    under :func:`~.voxel_hash.grid_of`'s cap) against 2, 3.2 against 4.3 ms on the real car
    pair's 4,427 samples, 0.52 against 1.02 ms on the outdoor pair's 1,081, 1.4 against 2.1
    ms on a simulated VLP-16 street's 2,200; the same neighbours (both exact). A k-d tree's
    build and threaded query takes 5.0 and 1.0 ms there. None (the tree then) when the
    spacing is unknown, the samples are fewer than k or too clustered.
    """
    if not spacing > 0 or len(pts) <= k:
        return None
    grid = grid_of(pts, 4.0 * spacing)
    if grid is None:
        return None
    return knn_rows(grid, pts, k)


@dataclass(frozen=True)
class RegistrationResult:
    """
    Outcome of one registration.

    ``T_target_source`` maps source points into the target frame. ``rmse`` is the RMS of
    the metric's residuals over the final inlier pairs [m] (lower is better); ``fitness``
    is inliers / sampled source points (higher is better). ``correspondences`` (K, 2)
    holds (row in the original source array, target index); ``covariance`` is the 6x6
    covariance of the pose error (rx, ry, rz, tx, ty, tz), ``sigma^2 H^-1``.
    """

    T_target_source: Transform
    converged: bool
    iterations: int
    rmse: float
    fitness: float
    correspondences: np.ndarray
    residuals: FloatArray
    weights: FloatArray
    history: List[Dict[str, float]]
    covariance: FloatArray
    degeneracy: Degeneracy
    time_s: float
    num_source_samples: int = 0
    extra: Dict[str, Any] = field(default_factory=dict)

    @property
    def num_correspondences(self) -> int:
        return int(self.correspondences.shape[0])

    def summary(self) -> Dict[str, Any]:
        """Return a JSON-ready summary, as the CLI's ``--json`` prints it."""
        return {'T_target_source': self.T_target_source.tolist(), 'converged': self.converged,
                'iterations': self.iterations, 'rmse': self.rmse, 'fitness': self.fitness,
                'num_correspondences': self.num_correspondences, 'time_s': self.time_s,
                'condition_number': self.degeneracy.condition_number,
                'degenerate': self.degeneracy.degenerate}

    def __repr__(self) -> str:
        return (f'RegistrationResult(converged={self.converged}, iterations={self.iterations}, '
                f'rmse={self.rmse:.6g}, fitness={self.fitness:.3f}, '
                f'pairs={self.num_correspondences}, time_s={self.time_s:.4f})')


class PreparedTarget:
    """A target prepared for every schedule level (reusable across registrations)."""

    def __init__(self, levels: List[TargetLevel], scales, time_s: float,
                 resolution: float) -> None:
        self.levels = levels
        self.scales = tuple(scales)
        self.time_s = time_s
        self.resolution = resolution


class Registration:
    """An ICP pipeline: one variant per stage, built and validated from a configuration."""

    def __init__(self, config: Optional[RegistrationConfig] = None) -> None:
        self.config = (config or load_config()).validate()
        c = self.config
        self.sampler = c.sampling.selected()
        self.matcher = c.matching.selected()
        self.weighter = c.weighting.selected()
        self.rejectors = c.rejection.selected()
        self.metric = METRICS.create(c.metric)
        self.solver = SOLVERS.create(c.solver)
        self.planar = c.dof == 'planar'
        m = self.metric
        # the per-point source features any stage asks for (normals and curvature come from
        # one PCA, covariances from the same neighbourhoods)
        self.needs_source_features = bool(
            m.needs_covariances
            or any(stage.needs_source_normals
                   for stage in (m, self.matcher, self.weighter, *self.rejectors)))

    def gate(self, resolution: float, scale: float) -> float:
        """Return the largest pair distance searched at a level: the tightest rejector gate."""
        return min((r.gate(resolution, scale) for r in self.rejectors), default=np.inf)

    def resolution(self, points) -> float:
        """Return the registration's length scale [m]: the voxel edge (given or automatic)."""
        return (self.sampler.fixed_resolution() or self.sampler.automatic_resolution(points)
                or _spacing(points))

    def __repr__(self) -> str:
        return f'Registration({self.config!r})'

    # ------------------------------------------------------------------ target
    def prepare_target(self, target: Any, normals: Optional[FloatArray] = None,
                       organized_shape=None, features: Optional[LocalFeatures] = None,
                       resolution: float = 0.0, index: Any = None,
                       ensure_features: Any = None) -> PreparedTarget:
        """
        Build search structures and features for every schedule level.

        ``features`` (normals, covariances, ... per target point, e.g. cached by a map) are
        used as they are when the target is not sampled; ``resolution`` [m] overrides the
        automatic length scale (a map keeps its voxel edge). ``index`` (a nearest-neighbour
        index over exactly these points, e.g. a map's voxel hash grid; see
        :meth:`~.matching.TargetLevel.nearest`) replaces the k-d tree of an unsampled target.
        ``ensure_features(rows)`` (with ``features``: rows computed on demand, e.g. a map's
        lazily featured points) is called with the rows about to be read (None: all).
        """
        if isinstance(target, PreparedTarget):
            return target
        t0 = time.perf_counter()
        c = self.config
        sampler = self.sampler
        model = None
        if isinstance(target, PointSet):
            # A point set is sampled like a raw cloud; only given normals are kept.
            if normals is None:
                normals = getattr(target, '_normals', None)
            target_pts = as_points(target.points, 'target')
        elif hasattr(target, 'closest_points'):
            model = target
            lo, hi = target.bounds()
            diag = float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
            spacing = sampler.fixed_resolution() or diag / 200.0
            target_pts = as_points(target.sample_points(min(spacing, diag / 50.0)), 'target')
        else:
            target_pts = as_points(target, 'target')
        if index is None:
            target_pts, normals = _finite(target_pts, normals)
        # an index (e.g. a voxel hash grid, which stores finite points only) covers exactly
        # the rows as given: they are used as they are, without a pass over the whole map
        if len(target_pts) == 0:
            raise RegistrationError('the target has no finite points')
        f = c.features
        res = resolution or self.resolution(target_pts)
        full = None
        # Levels are built finest first; a hierarchical sampler samples each coarser one from
        # the previous level's points (the points are the same kind, the cost falls).
        order = np.argsort(c.schedule.scales)
        by_level: Dict[int, TargetLevel] = {}
        base_idx = np.arange(len(target_pts))
        for li in order:
            s = c.schedule.scales[li]
            feats = None
            if c.sampling_apply_to in ('target', 'both') and model is None:
                tn = normals
                if (sampler.needs_normals or not sampler.dense) and tn is None:
                    # sparse samplers: features from the full cloud (see _prepare_source)
                    if full is None:
                        full = estimate_features(target_pts, f.k_neighbors)
                    tn = full.normals
                if sampler.hierarchical:
                    idx = base_idx[sampler(target_pts[base_idx], None, s, res)]
                    base_idx = idx
                else:
                    idx = sampler(target_pts, tn, s, res)
                if full is not None and not sampler.dense:
                    feats = full.take(idx)
            else:
                idx = None
                feats = features
            whole = idx is None
            if whole:         # unsampled target: one index and one feature set for all levels
                shared = next(iter(by_level.values()), None)
                if shared is not None:
                    by_level[li] = shared
                    continue
            by_level[li] = TargetLevel(
                target_pts if whole else target_pts[idx], f.k_neighbors,
                f.covariance_epsilon, model=model,
                organized_shape=organized_shape if whole or len(idx) == len(target_pts)
                else None,
                viewpoint=np.array([f.viewpoint_x, f.viewpoint_y, f.viewpoint_z]),
                normals=normals if whole or normals is None else normals[idx],
                features=feats, index=index if whole and model is None else None,
                ensure_features=ensure_features if whole and feats is not None else None)
        levels = [by_level[i] for i in range(len(c.schedule.scales))]
        return PreparedTarget(levels, c.schedule.scales, time.perf_counter() - t0, res)

    # ------------------------------------------------------------------ register
    def register(self, source: Any, target: Any,
                 init_T_target_source: Optional[Transform] = None,
                 source_normals: Optional[FloatArray] = None) -> RegistrationResult:
        """Align ``source`` to ``target`` starting from ``init_T_target_source``."""
        t_start = time.perf_counter()
        c = self.config
        src = as_points(getattr(source, 'points', source), 'source')
        src_rows = np.arange(len(src))
        finite = np.all(np.isfinite(src), axis=1)
        if not finite.all():
            src, src_rows = src[finite], src_rows[finite]
            source_normals = None if source_normals is None else source_normals[finite]
        if len(src) < self.metric.min_pairs:
            raise RegistrationError(
                f'the source has {len(src)} finite points; {self.config.metric} needs at least '
                f'{self.metric.min_pairs}')
        T = np.eye(4) if init_T_target_source is None else np.array(
            init_T_target_source, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f'Expected `init_T_target_source` to be a finite 4x4 matrix, '
                             f'got shape {T.shape}')
        T = orthonormalize(T, name='init_T_target_source')
        if self.planar:
            T = project_planar(T)
        targets = self.prepare_target(target)
        history: List[Dict[str, float]] = []
        converged = False
        total_iter = 0
        last = None
        res = targets.resolution
        sources = self._prepare_source_levels(src, source_normals, targets.scales, res)
        for level, (scale, tgt) in enumerate(zip(targets.scales, targets.levels)):
            pts, nrm, cov, curv, rows = sources[level]
            gate = self.gate(res, scale)
            converged = False
            prev_cost = None
            recent: List[Transform] = []
            for it in range(c.convergence.max_iterations):
                corr, w = self._pairs(T, pts, nrm, cov, curv, tgt, gate, scale, res)
                if len(corr) < self.metric.min_pairs:
                    raise RegistrationError(
                        f'only {len(corr)} correspondences within {gate:.4g} m at iteration '
                        f'{total_iter}; {c.metric} needs {self.metric.min_pairs} (is the '
                        'initial guess or the max_distance gate too far off?)')
                delta = self.solver.step(self.metric, corr, w, self.planar)
                if not np.all(np.isfinite(delta)):
                    raise RegistrationError('the minimiser returned a non-finite update')
                T = delta @ T
                if self.planar:
                    T = project_planar(T)
                total_iter += 1
                dt = float(np.linalg.norm(delta[:3, 3]))
                dr = rotation_angle(delta[:3, :3])
                r = self.metric.residuals(corr)
                cost = float(np.sum(w * r * r) / max(np.sum(w), 1e-300))
                history.append({'level': level, 'iteration': total_iter,
                                'num_correspondences': len(corr),
                                'rmse': float(np.sqrt(cost)),
                                'fitness': len(corr) / len(pts), 'delta_translation': dt,
                                'delta_rotation': dr})
                rel = (abs(prev_cost - cost) / max(prev_cost, 1e-300)
                       if prev_cost is not None else np.inf)
                prev_cost = cost
                # coarse levels only need to hand over a good start: tolerances x scale
                t_tol = c.convergence.translation_tol * scale
                r_tol = c.convergence.rotation_tol * scale
                if (dt < t_tol and dr < r_tol) or rel < c.convergence.relative_error_tol \
                        or _revisited(T, recent, t_tol, r_tol):
                    converged = True
                    break
                recent = (recent + [T])[-_CYCLE:]
            last = (pts, nrm, cov, curv, rows, tgt, gate, scale, corr)
        pts, nrm, cov, curv, rows, tgt, gate, scale, corr = last
        T = orthonormalize(T)
        # The solution's pairs: the last iteration's, re-evaluated at T without a search (the
        # last step moved T by less than the tolerances when converged; a search there cost a
        # whole nearest-neighbour pass, 0.7 ms on the real car pair, for the same pairs). A
        # model target's closest points move with T: searched again.
        corr, w = self._pairs(T, pts, nrm, cov, curv, tgt, gate, scale, targets.resolution,
                              fixed=corr if tgt.model is None else None)
        if len(corr) < self.metric.min_pairs:
            raise RegistrationError(f'only {len(corr)} correspondences at the solution')
        r = self.metric.residuals(corr)
        covariance, degeneracy = self._uncertainty(corr, w, pts)
        pairs = np.stack([src_rows[rows[corr.source_idx]], corr.target_idx], axis=1)
        return RegistrationResult(
            T_target_source=T, converged=converged, iterations=total_iter,
            rmse=float(np.sqrt(np.mean(r * r))), fitness=len(corr) / len(pts),
            correspondences=pairs, residuals=r, weights=w, history=history,
            covariance=covariance, degeneracy=degeneracy,
            time_s=time.perf_counter() - t_start, num_source_samples=len(pts),
            extra={'target_points': corr.target_points})

    # ------------------------------------------------------------------ helpers
    def _prepare_source_levels(self, src, source_normals, scales, res):
        """Per-level sampled sources, finest first; hierarchical ones each from the previous."""
        out = {}
        base = np.arange(len(src))
        for li in np.argsort(scales):
            if self.sampler.hierarchical and self.config.sampling_apply_to in (
                    'source', 'both'):
                pts, nrm, cov, curv, rows = self._prepare_source(
                    src[base], None if source_normals is None else source_normals[base],
                    scales[li], res)
                rows = base[rows]
                base = rows
                out[li] = (pts, nrm, cov, curv, rows)
            else:
                out[li] = self._prepare_source(src, source_normals, scales[li], res)
        return [out[i] for i in range(len(scales))]

    def _prepare_source(self, src, source_normals, scale, res):
        """
        Sample the source and compute the features the stages need.

        A dense sampler keeps a regular cloud, so features come from the sampled points
        (as small_gicp does); sparse samplers (random, uniform, normal-space, stable)
        would leave irregular neighbourhoods, so their features come from the full cloud.
        """
        c = self.config
        f = c.features
        vp = np.array([f.viewpoint_x, f.viewpoint_y, f.viewpoint_z])
        needs = self.needs_source_features
        sparse = not self.sampler.dense
        full = None
        if c.sampling_apply_to in ('source', 'both'):
            pre = source_normals
            if (self.sampler.needs_normals or (needs and sparse)) and pre is None:
                full = estimate_features(src, f.k_neighbors, viewpoint=vp)
                pre = full.normals
            rows = self.sampler(src, pre, scale, res)
        else:
            rows = np.arange(len(src))
        pts = src[rows]
        nrm = cov = curv = None
        if needs:
            if full is not None:
                feats = full.take(rows)
            else:
                nb = _sample_neighbours(pts, f.k_neighbors, self.sampler.spacing(scale, res))
                feats = estimate_features(pts, f.k_neighbors, None if nb is not None else
                                          cKDTree(pts), vp, neighbours=nb)
            nrm = feats.normals if source_normals is None else source_normals[rows]
            curv = feats.curvature
            if self.metric.needs_covariances:
                cov = regularized_covariances(feats, f.covariance_epsilon)
        return pts, nrm, cov, curv, rows

    def _pairs(self, T, pts, nrm, cov, curv, tgt: TargetLevel, gate, scale, res,
               fixed: Optional[Correspondences] = None):
        """
        Return the pairs at ``T``: matched, rejected, weighted, with what the metric needs.

        ``fixed`` (pairs of a point-set target from an earlier ``T``): its source and target
        rows are kept and re-evaluated at ``T`` instead of searched again.
        """
        moved = transform_points(T, pts)
        mn = None if nrm is None else rotate_vectors(T, nrm)
        if fixed is None:
            corr = self.matcher(moved, tgt, gate, source_normals=mn, source_curvature=curv)
        else:
            corr = pair_up(fixed.source_idx, fixed.target_idx, moved, tgt,
                           fixed.target_points, fixed.target_normals)
        si = corr.source_idx
        if mn is not None:
            corr.source_normals = mn[si]
        if corr.target_normals is None and (self.metric.needs_target_normals
                                            or mn is not None):
            corr.target_normals = tgt.normals_at(corr.target_idx)
        ctx = RejectionContext(scale=scale, source=moved, target=tgt, resolution=res)
        for rej in self.rejectors:
            if len(corr) == 0:
                break
            keep = rej(corr, ctx)
            if not keep.all():
                corr = corr.subset(keep)
        r = self.metric.residuals(corr) if len(corr) else np.zeros(0)
        w = self.weighter(corr, r, gate) if len(corr) else np.zeros(0)
        nz = w > 0
        if not nz.all():
            corr, w = corr.subset(nz), w[nz]
        if cov is not None:   # covariances only for the surviving pairs (the metric's input)
            corr.source_cov = rotate_covariances(T[:3, :3], cov, corr.source_idx)
            if tgt.model is not None:
                corr.target_cov = plane_covariances(corr.target_normals, tgt.covariance_epsilon)
            else:
                corr.target_cov = tgt.covariances_at(corr.target_idx, corr.target_normals)
        return corr, w

    def _uncertainty(self, corr: Correspondences, w, pts):
        """Covariance ``sigma^2 H^-1`` and conditioning of the metric's normal equations."""
        H, _, cost, nres = self.metric.system(corr, w)
        ndof = 3 if self.planar else 6
        sigma2 = cost / max(nres - ndof, 1)
        c = pts - pts.mean(axis=0)
        L = float(np.sqrt(np.mean(np.einsum('ij,ij->i', c, c)))) or 1.0
        S = np.diag([1.0 / L] * 3 + [1.0] * 3)
        idx = PLANAR_IDX if self.planar else np.arange(6)
        Hs = (S @ H @ S)[np.ix_(idx, idx)]
        lam, vec = np.linalg.eigh(Hs)
        lam = np.clip(lam, 0.0, None)
        cond = float(lam[-1] / lam[0]) if lam[0] > 0 else float('inf')
        weak = lam < 1e-2 * max(lam[-1], 1e-300)
        dirs = np.zeros((int(weak.sum()), 6))
        if weak.any():
            full = vec[:, weak].T
            dirs[:, idx] = full
        cov = np.zeros((6, 6))
        Hr = H[np.ix_(idx, idx)]
        try:
            cov[np.ix_(idx, idx)] = sigma2 * np.linalg.pinv(Hr)
        except np.linalg.LinAlgError:
            cov[:] = np.inf
        return cov, Degeneracy(cond, lam, dirs, bool(weak.any()))


def _spacing(points) -> float:
    """Median nearest-neighbour spacing of (a subsample of) a cloud, for tiny clouds."""
    if len(points) < 2:
        return 1.0
    sub = points[:: max(1, len(points) // 2000)]
    d, _ = cKDTree(points).query(sub, k=2)
    return float(np.median(d[:, 1])) or 1.0


def _finite(points, normals):
    ok = np.all(np.isfinite(points), axis=1)
    if ok.all():
        return points, normals
    return points[ok], None if normals is None else normals[ok]


def register(source: Any, target: Any, config: Optional[RegistrationConfig] = None,
             init_T_target_source: Optional[Transform] = None) -> RegistrationResult:
    """One-call registration of ``source`` onto ``target`` (arrays or models)."""
    return Registration(config).register(source, target, init_T_target_source)
