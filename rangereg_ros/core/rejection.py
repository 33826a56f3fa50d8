"""
Stage 4 of Rusinkiewicz-Levoy (2001): rejecting outlier pairs.

Rejectors return a keep-mask; the configured list is applied in order, each on the pairs
the previous ones kept (libpointmatcher's multiplicative outlier weights, as booleans).
Distance thresholds are multiplied by the schedule's level ``scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .geometry import query_workers
from .matching import TargetLevel
from .registry import check_range, Registry
from .types import BoolArray, Correspondences


@dataclass
class RejectionContext:
    """
    What rejectors may need besides the pairs.

    The level scale, the sampled source (transformed) for reciprocity, the prepared target
    level for boundaries, and the registration's resolution [m].
    """

    scale: float
    source: np.ndarray
    target: TargetLevel
    resolution: float = 0.0


class Rejector:
    """
    A rejection variant: the stage's interface and the defaults of its capabilities.

    ``needs_source_normals`` asks the loop to attach source (and target) normals to the
    pairs. ``gate(resolution, scale)`` is the largest pair distance the rejector can keep at
    a level [m]; the matcher's search stops at the smallest gate of the configured
    rejectors, so a rejector that declares one must reject every pair beyond it.
    """

    name: str
    needs_source_normals = False

    def __post_init__(self) -> None:
        check_range(f'rejection.{self.name}', self)

    def __call__(self, corr: Correspondences, ctx: RejectionContext) -> BoolArray:
        raise NotImplementedError

    def gate(self, resolution: float, scale: float) -> float:
        """Return the largest pair distance this rejector keeps [m] (``np.inf``: no bound)."""
        return np.inf


REJECTORS: Registry[Rejector] = Registry('rejection')


@REJECTORS.register('max_distance')
@dataclass(frozen=True)
class MaxDistanceRejector(Rejector):
    """
    Pairs farther apart than a gate (Zhang 1994's fixed distance threshold).

    The gate is ``max_distance`` [m], or, when that is 0, ``factor`` times the
    registration's resolution (the voxel edge); both are scaled by the schedule level.
    """

    max_distance: float = field(default=0.0, metadata={
        'doc': 'largest pair distance [m], scaled by schedule.scales; 0 = factor x resolution',
        'range': (0.0, None)})
    factor: float = field(default=5.0, metadata={
        'doc': 'automatic gate in multiples of the resolution', 'range': (0.0, None)})

    def gate(self, resolution: float, scale: float) -> float:
        base = self.max_distance or self.factor * resolution
        return base * scale if base > 0 else np.inf

    def __call__(self, corr, ctx):
        return corr.distances <= self.gate(ctx.resolution, ctx.scale)


@REJECTORS.register('trimmed')
@dataclass(frozen=True)
class TrimmedRejector(Rejector):
    """Keep the ``ratio`` fraction of pairs with the smallest distances (Chetverikov 2002)."""

    ratio: float = field(default=0.9, metadata={'doc': 'fraction kept', 'range': (0.01, 1.0)})

    def __call__(self, corr, ctx):
        if len(corr) == 0:
            return np.zeros(0, dtype=bool)
        return corr.distances <= np.quantile(corr.distances, self.ratio)


@REJECTORS.register('sigma')
@dataclass(frozen=True)
class SigmaRejector(Rejector):
    """Pairs farther than ``k`` standard deviations above the mean distance (Masuda 1996)."""

    k: float = field(default=2.5, metadata={'doc': 'standard deviations', 'range': (0.0, None)})

    def __call__(self, corr, ctx):
        d = corr.distances
        if len(d) == 0:
            return np.zeros(0, dtype=bool)
        return d <= d.mean() + self.k * d.std()


@REJECTORS.register('median')
@dataclass(frozen=True)
class MedianRejector(Rejector):
    """Pairs farther than ``factor`` times the median distance (Diebel et al. 2004)."""

    factor: float = field(default=3.0, metadata={'doc': 'multiple of the median distance',
                                                 'range': (0.0, None)})

    def __call__(self, corr, ctx):
        d = corr.distances
        if len(d) == 0:
            return np.zeros(0, dtype=bool)
        return d <= self.factor * np.median(d)


@REJECTORS.register('normal_angle')
@dataclass(frozen=True)
class NormalAngleRejector(Rejector):
    """Pairs whose normals differ by more than ``max_angle`` (Zhang 1994; Pulli 1999)."""

    needs_source_normals = True

    max_angle: float = field(default=0.785, metadata={'doc': 'largest normal angle [rad]',
                                                      'range': (0.0, 3.1416)})

    def __call__(self, corr, ctx):
        if corr.source_normals is None or corr.target_normals is None:
            return np.ones(len(corr), dtype=bool)
        cos = np.einsum('ij,ij->i', corr.source_normals, corr.target_normals)
        return cos >= np.cos(self.max_angle)


@REJECTORS.register('boundary')
@dataclass(frozen=True)
class BoundaryRejector(Rejector):
    """
    Rejects pairs whose target point lies on the target's border (Turk and Levoy 1994).

    Such pairs otherwise drag partially overlapping scans together.
    """

    def __call__(self, corr, ctx):
        target = ctx.target
        analytic = target.model is not None and not hasattr(target.model, 'boundary_mask')
        if len(corr) == 0 or analytic:
            return np.ones(len(corr), dtype=bool)
        idx = corr.target_idx
        ok = (idx >= 0) & (idx < len(target))
        keep = np.ones(len(corr), dtype=bool)
        keep[ok] = ~target.boundary[idx[ok]]
        return keep


@REJECTORS.register('one_to_one')
@dataclass(frozen=True)
class OneToOneRejector(Rejector):
    """
    Keeps reciprocal pairs only (Pajdla and Van Gool 1995's reciprocal correspondence).

    The source point must also be the matched target point's nearest source point.
    """

    def __call__(self, corr, ctx):
        if len(corr) == 0:
            return np.zeros(0, dtype=bool)
        tree = cKDTree(ctx.source)
        _, back = tree.query(corr.target_points, k=1, workers=query_workers(len(corr)))
        return back == corr.source_idx


@REJECTORS.register('inconsistent_pairs')
@dataclass(frozen=True)
class InconsistentPairsRejector(Rejector):
    """
    Pairs inconsistent with their neighbours (Dorai, Wang, Jain and Johnson 1998).

    A rigid motion preserves distances, so for pairs (p_i, q_i) and (p_j, q_j) the
    discrepancy ``| |p_i - p_j| - |q_i - q_j| |`` is small for correct pairs. Each pair is
    compared with its ``k`` nearest pairs (in the source); it is rejected when the median
    discrepancy exceeds ``tolerance`` times the median neighbour distance.
    """

    k: int = field(default=8, metadata={'doc': 'neighbouring pairs compared', 'range': (1, 64)})
    tolerance: float = field(default=0.25, metadata={
        'doc': 'allowed discrepancy relative to the neighbour distance', 'range': (0.0, None)})

    def __call__(self, corr, ctx):
        n = len(corr)
        if n <= self.k:
            return np.ones(n, dtype=bool)
        p, q = corr.source_points, corr.target_points
        dist, nb = cKDTree(p).query(p, k=self.k + 1, workers=query_workers(n, self.k))
        nb = nb[:, 1:]
        dp = dist[:, 1:]
        dq = np.linalg.norm(q[:, None, :] - q[nb], axis=2)
        disc = np.median(np.abs(dp - dq), axis=1)
        return disc <= self.tolerance * np.maximum(np.median(dp, axis=1), 1e-12)
