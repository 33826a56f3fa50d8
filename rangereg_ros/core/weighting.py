"""
Stage 3 of Rusinkiewicz-Levoy (2001): weighting the pairs.

A weighter maps per-pair residuals ``r`` (metres, from the error metric) to weights in
[0, 1]. The robust kernels are the IRLS weights ``w(r) = rho'(r) / r`` of M-estimators
(Zhang 1994; Black and Rangarajan 1996); their scale is fixed (``scale``, m) or
re-estimated each iteration from the median absolute deviation (``scale_estimate: mad``,
sigma = 1.4826 MAD).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .registry import check_range, Registry
from .types import Correspondences, FloatArray


class Weighter:
    """
    A weighting variant: the stage's interface and the defaults of its capabilities.

    ``needs_source_normals`` asks the loop to attach source (and target) normals to the
    pairs; ``max_distance`` is the search gate of the level [m] (``np.inf``: none).
    """

    name: str
    needs_source_normals = False

    def __post_init__(self) -> None:
        check_range(f'weighting.{self.name}', self)

    def __call__(self, corr: Correspondences, residuals: FloatArray,
                 max_distance: float) -> FloatArray:
        raise NotImplementedError


WEIGHTERS: Registry[Weighter] = Registry('weighting')


@WEIGHTERS.register('constant')
@dataclass(frozen=True)
class ConstantWeighter(Weighter):
    """Every pair weighs 1 (Besl and McKay 1992)."""

    def __call__(self, corr, residuals, max_distance):
        return np.ones(len(corr))


@WEIGHTERS.register('distance')
@dataclass(frozen=True)
class DistanceWeighter(Weighter):
    """``w = 1 - d / d_max`` (Godin, Rioux and Baribeau 1994)."""

    max_distance: float = field(default=0.0, metadata={
        'doc': 'd_max [m]; 0 uses the largest pair distance', 'range': (0.0, None)})

    def __call__(self, corr, residuals, max_distance):
        d = corr.distances
        dmax = self.max_distance or (float(d.max()) if len(d) else 1.0)
        return np.clip(1.0 - d / max(dmax, 1e-12), 0.0, 1.0)


@WEIGHTERS.register('normal_compatibility')
@dataclass(frozen=True)
class NormalCompatibilityWeighter(Weighter):
    """``w = n_source . n_target`` clipped at 0 (Godin, Rioux and Baribeau 1994)."""

    needs_source_normals = True

    def __call__(self, corr, residuals, max_distance):
        if corr.source_normals is None or corr.target_normals is None:
            return np.ones(len(corr))
        return np.clip(np.abs(np.einsum('ij,ij->i', corr.source_normals, corr.target_normals)),
                       0.0, 1.0)


_SCALE_DOC = {'doc': 'kernel scale [m] when scale_estimate is fixed', 'range': (1e-9, None)}
_EST_DOC = {'doc': 'fixed | mad (1.4826 x median absolute residual, re-estimated)',
            'choices': ('fixed', 'mad')}


class _Robust(Weighter):
    """Shared scale handling of the robust kernels."""

    def sigma(self, r: FloatArray) -> float:
        if self.scale_estimate == 'mad' and len(r):
            return max(1.4826 * float(np.median(np.abs(r))), 1e-9)
        return self.scale

    def __call__(self, corr, residuals, max_distance):
        r = np.abs(residuals)
        return self.kernel(r / (self.c * self.sigma(r)))


@WEIGHTERS.register('huber')
@dataclass(frozen=True)
class HuberWeighter(_Robust):
    """Huber: ``w = 1`` for ``|u| <= 1``, else ``1 / |u|``, ``u = r / (c sigma)``."""

    scale: float = field(default=0.05, metadata=_SCALE_DOC)
    scale_estimate: str = field(default='fixed', metadata=_EST_DOC)
    c: float = field(default=1.345, metadata={'doc': 'tuning constant (95% efficiency)',
                                              'range': (1e-6, None)})

    @staticmethod
    def kernel(u):
        return np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))


@WEIGHTERS.register('cauchy')
@dataclass(frozen=True)
class CauchyWeighter(_Robust):
    """Cauchy (Lorentzian): ``w = 1 / (1 + u^2)``."""

    scale: float = field(default=0.05, metadata=_SCALE_DOC)
    scale_estimate: str = field(default='fixed', metadata=_EST_DOC)
    c: float = field(default=2.3849, metadata={'doc': 'tuning constant', 'range': (1e-6, None)})

    @staticmethod
    def kernel(u):
        return 1.0 / (1.0 + u**2)


@WEIGHTERS.register('geman_mcclure')
@dataclass(frozen=True)
class GemanMcClureWeighter(_Robust):
    """Geman-McClure: ``w = 1 / (1 + u^2)^2`` (Geman and McClure 1987)."""

    scale: float = field(default=0.05, metadata=_SCALE_DOC)
    scale_estimate: str = field(default='fixed', metadata=_EST_DOC)
    c: float = field(default=1.0, metadata={'doc': 'tuning constant', 'range': (1e-6, None)})

    @staticmethod
    def kernel(u):
        return 1.0 / (1.0 + u**2) ** 2


@WEIGHTERS.register('tukey')
@dataclass(frozen=True)
class TukeyWeighter(_Robust):
    """Tukey biweight: ``w = (1 - u^2)^2`` for ``|u| < 1``, else 0 (Beaton and Tukey 1974)."""

    scale: float = field(default=0.05, metadata=_SCALE_DOC)
    scale_estimate: str = field(default='fixed', metadata=_EST_DOC)
    c: float = field(default=4.685, metadata={'doc': 'tuning constant (95% efficiency)',
                                              'range': (1e-6, None)})

    @staticmethod
    def kernel(u):
        return np.where(u < 1.0, (1.0 - u**2) ** 2, 0.0)
