"""
Nonrigid surface-motion analysis: one Gaussian-RBF motion field over the whole surface.

The motion of the before-surface is the field (Laskov & Kambhamettu, PAMI 2003, sec. 4)

    V(x) = A x + t + sum_j w_j exp(-|x - c_j|^2 / (2 sigma^2)),

with centres ``c_j`` a farthest-point subset of the before-surface. It is estimated by
least squares, iterating correspondences and field, on

* closeness of corresponding points: ``x + V(x) = y`` (point-to-point) and
  ``n'.(x + V(x) - y) = 0`` (point-to-plane), matched both ways with k-d trees;
* the nonrigid shape relationship in each point's principal frame (r1, r2, n), with the
  orthogonal principal parameterisation (E = G = 1, F = 0 at the point; Kambhamettu &
  Goldgof, CVGIP:IU 1994, sec. 3). After motion the tangents are
  ``X'_1 = r1 + J r1`` and ``X'_2 = r2 + J r2`` (J = dV/dx), so

  - the after-motion normal is ``n' ~ X'_1 x X'_2``: the observed after-surface normal
    must satisfy ``n'_obs . X'_1 = n'_obs . X'_2 = 0`` (linear in the field);
  - the first fundamental form after motion is ``E' = |X'_1|^2``, ``F' = X'_1.X'_2``,
    ``G' = |X'_2|^2`` and the modulus of dilation (area ratio) is
    ``delta = sqrt(E'G' - F'^2) / sqrt(EG - F^2) = |X'_1 x X'_2|``;
  - the divergence of the motion over the surface is ``div = r1.J r1 + r2.J r2``.

  Under conformal (homothetic) motion the Gaussian curvature scales as ``K' = K / delta``
  (Kambhamettu & Goldgof 1994, eq. for homothetic motion), which gives an observed
  dilation ``delta_obs = K / K'`` where both curvatures are reliable, and 1 (isometry,
  e.g. bending) elsewhere;
* smoothness: the RKHS norm of the RBF part, ``lambda tr(W^T G_cc W)`` (the motion
  coherence term of Myronenko & Song, PAMI 2010, eq. (21)), annealed from strong to weak.

The field is a sum of levels, fitted coarse to fine (``scales``): each coarser level has a
quarter of the centres (a prefix of the farthest-point order) and about twice the width,
and each finer level fits what the coarser ones left, so large smooth bends are captured by
wide kernels before the fine ones can settle into a local minimum. Correspondences are
found with k-d trees as an area-weighted Gaussian mean of the k nearest points (a sparse
form of the CPD soft assignment) whose width never falls below the sample spacing, and the
point-to-point weight decays over the levels (``point_weight_final``): near convergence
the tangential offset to independently placed samples is sampling noise, and the
point-to-plane and normal terms carry the fine fit. The default observed dilation
(``dilation_target='auto'``) is the isometric prior ``delta_obs = 1`` (bending without
stretch: the assumption of the paper-bending experiments, and nearly true of skin) unless
the coarse soft-assignment field below finds a stretch; it is not used with given
correspondences, and ``dilation_weight=0`` turns it off.

Closeness of independently sampled surfaces fixes the motion along the normal but hardly
along the surface (the aperture problem): on an unevenly sampled surface soft and closest-
point targets are biased up the density gradient and towards the interior at borders, and
the field slides sideways. Every level after the coarsest (``tangential_levels``) therefore
pays ``tangential_weight * ((r1.dV)^2 + (r2.dV)^2)`` for the tangential part of its own
increment ``dV`` (the coarse levels still take large tangential motion such as bending).
The coarse levels pay it too (``coarse_tangential``), but only where the surfaces already
coincide: where the zero-motion point-to-plane distance, averaged over a neighbourhood, is
within about ``still_factor`` times that between neighbouring samples of the after-surface
itself, the data demand no motion, and a localised motion (a smile) must not drag the rest
of the surface sideways; regions that do move keep their tangential freedom. In those
still regions the finer levels pay for the tangential part of the whole motion rather
than of their increment, so they cancel what the wide coarse kernels carried there from
the moving region, and a still prior (``still_weight``) pulls the whole motion, along the
normal too, to zero: a field with hundreds of weights otherwise fits the sampling noise of
two independent samplings there. That first still test misses much of a still region next
to a moving one (its neighbourhood distance is raised by sampling noise, not motion), so a
second one reads the fitted field itself: where it lowers the neighbourhood distance by
less than ``still_gain``, it fits noise, and the finest level is fitted again with the
still prior there too (not within half its RBF width of the moving region, whose border
it would hold back). At the end the field is kept only if it lowers the
symmetric point-to-plane distance between the surfaces by more than ``zero_motion_margin``
below that of no motion (``zero_motion_check``): otherwise the surfaces coincide within
the sampling spacing and the fitted field explains nothing but sampling noise. None of
this applies to given correspondences.

``method='full'`` uses the exact relations above (the dilation one linearised by
Gauss-Newton at every iteration). ``method='small_deformation'`` uses their first-order
forms, the small-deformation approximation of Kambhamettu & Goldgof (1994):
``n' ~ n - (n.J r1) r1 - (n.J r2) r2`` and ``delta ~ 1 + div``.

Large deformations (:mod:`.nonrigid_soft`). Where the surfaces lie farther apart than a few
sample spacings (``soft_gap``) closest points are wrong, and from no motion the levels can
settle in a squeezed local minimum (a 180-degree roll). A coarse stage then fits a wide
field by soft assignments with an annealed variance (EM-ICP, Granger & Pennec 2002; the
deterministic annealing of TPS-RPM, Chui & Rangarajan 2003; the E-step, outlier term and
motion coherence of CPD, Myronenko & Song 2010), and the fine levels are run from it as
well as from no motion: estimate, warp, re-estimate with narrower RBFs. The soft start is
kept where the start from no motion clearly failed to reach the after-surface (its
symmetric point-to-plane distance is over ``1/soft_preference`` times larger) or where the
surface stretches. The coarse field also decides the priors (``dilation_target='auto'``):
when its median modulus of dilation differs from 1 by more than ``stretch_threshold`` the
surface stretches, the isometric prior is replaced by the coarse field's own dilation and
the tangential penalty is off. When the soft assignment converges far below the sample
spacing (``exact_factor``: the two sets are the same samples, moved, as the 2-D fish) its
field is the answer and the closest-point levels are skipped.

Curves. Point sets of shape (N, 2) are curves: the field is 2-D, each point's frame is its
tangent ``t`` and normal ``n`` (``r1 = t``; ``r2`` and ``k2`` are zero in the results), the
modulus of dilation is the length ratio ``|t + J t|`` and the divergence ``t.J t``.

Memory is O((N + M) K) for N points and K basis functions: centres are a subset, matching
uses k-d trees and every per-point quantity is evaluated in chunks; the least-squares system
is (3K x 3K). The coarse stage holds (soft_points x soft_points) assignments.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
from scipy import linalg
from scipy.spatial import cKDTree

from .config import ParamSpec, replace_section, section_dict, section_specs
from .icp import register
from .nonrigid_soft import (dilation_gradients, local_frames, moved_normals,
                            soft_assignment_field)
from .registry import check_range
from .solvers import closed_form_solve
from .types import ConfigError, FloatArray, IntArray, Points, RegistrationError

_METHODS = ('full', 'small_deformation')
_DILATION_TARGETS = ('auto', 'isometric', 'curvature')
_CHUNK = 4096


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class MotionConfig:
    """Hyperparameters of the motion analysis (CLI ``--set K=V``, ROS ``motion.<field>``)."""

    method: str = field(default='full', metadata={
        'doc': 'nonrigid shape relationship: full (exact) or small_deformation (first order)',
        'choices': _METHODS})
    sigma: float = field(default=0.0, metadata={
        'doc': 'Gaussian RBF width [m]; 0 = sigma_factor x mean centre spacing',
        'range': (0.0, None)})
    sigma_factor: float = field(default=1.5, metadata={
        'doc': 'automatic sigma as a multiple of the mean nearest-centre spacing',
        'range': (0.1, 20.0)})
    scales: int = field(default=3, metadata={
        'doc': 'coarse-to-fine levels: each coarser level has 1/4 of the centres and about '
               'twice the RBF width, and is fitted first', 'range': (1, 6)})
    max_centres: int = field(default=150, metadata={
        'doc': 'RBF centres (farthest-point subset of the before-surface)',
        'range': (4, 5000)})
    max_fit_points: int = field(default=4000, metadata={
        'doc': 'points per surface used in each least-squares fit (random subset)',
        'range': (50, 1000000)})
    iterations: int = field(default=40, metadata={
        'doc': 'maximum correspondence / field iterations', 'range': (1, 1000)})
    anneal_iterations: int = field(default=20, metadata={
        'doc': 'iterations over which smoothness decays from smoothness_start to smoothness',
        'range': (0, 1000)})
    tolerance: float = field(default=1.0e-4, metadata={
        'doc': 'stop when fit points move less than this fraction of the surface size '
               '(after annealing)', 'range': (0.0, 1.0)})
    smoothness: float = field(default=1.0e-3, metadata={
        'doc': 'final weight of the RBF smoothness (RKHS norm) term', 'range': (0.0, None)})
    smoothness_start: float = field(default=0.01, metadata={
        'doc': 'initial smoothness weight (coarse-to-fine annealing)', 'range': (0.0, None)})
    point_weight: float = field(default=1.0, metadata={
        'doc': 'weight of point-to-point closeness of corresponding points',
        'range': (0.0, None)})
    point_weight_final: float = field(default=0.1, metadata={
        'doc': 'point-to-point weight at the finest level (geometric decay from '
               'point_weight over the levels): near convergence the tangential offset to '
               'the nearest samples is sampling noise, not motion', 'range': (0.0, None)})
    plane_weight: float = field(default=1.0, metadata={
        'doc': 'weight of point-to-plane closeness (after-surface normal)',
        'range': (0.0, None)})
    tangential_weight: float = field(default=10.0, metadata={
        'doc': 'weight of a penalty on the tangential part (along r1, r2 of the before-'
               'surface) of each finer level\'s motion: closest-point and point-to-plane '
               'closeness barely constrain sliding along a smooth surface, so without it an '
               'unevenly sampled surface drifts sideways; a surface that stretches does slide '
               'along itself: set 0 (with dilation_weight=0) for those', 'range': (0.0, None)})
    tangential_levels: int = field(default=1, metadata={
        'doc': 'the tangential penalty skips this many of the coarsest levels',
        'range': (0, 6)})
    coarse_tangential: float = field(default=1.0, metadata={
        'doc': 'factor on tangential_weight for the levels the tangential penalty skips '
               '(tangential_levels), applied only where the surfaces already coincide '
               '(see still_factor)', 'range': (0.0, None)})
    still_factor: float = field(default=0.75, metadata={
        'doc': 'a point is still where its neighbourhood\'s mean zero-motion point-to-plane '
               'distance is within about this multiple of the mean distance between '
               'neighbouring samples of the after-surface itself',
        'range': (0.1, 100.0)})
    still_neighbors: int = field(default=100, metadata={
        'doc': 'fit points over which the zero-motion distance of the still test is averaged: '
               'wide enough that a region moving along itself, whose distance is small here '
               'and there, is not taken for still', 'range': (1, 10000)})
    still_weight: float = field(default=100.0, metadata={
        'doc': 'weight of the still prior: the whole motion (not only its tangential part) '
               'is pulled to zero where the surfaces are still (see still_factor), so that '
               'sampling noise and the wide kernels of a nearby moving region do not move '
               'them (0: off)', 'range': (0.0, None)})
    still_gain: float = field(default=0.03, metadata={
        'doc': 'the finest level is fitted again with the still prior also where the fitted '
               'field lowers the neighbourhood-mean point-to-plane distance by less than '
               'this fraction (fully from twice this gain down to it): the field fits only '
               'sampling noise there (0: off)', 'range': (0.0, 0.5)})
    zero_motion_margin: float = field(default=0.01, metadata={
        'doc': 'zero_motion_check keeps the field only when it lowers the distance by more '
               'than this fraction: any fit with hundreds of weights lowers it a little by '
               'fitting sampling noise', 'range': (0.0, 0.5)})
    normal_weight: float = field(default=0.05, metadata={
        'doc': 'weight of the normal relationship n_after . (r + J r) = 0',
        'range': (0.0, None)})
    dilation_weight: float = field(default=1.0, metadata={
        'doc': 'weight of the modulus-of-dilation relationship (0: off). With the isometric '
               'target it keeps large bends out of the squeezed local minimum and damps '
               'tangential drift, but biases surfaces that do stretch: set 0 for those',
        'range': (0.0, None)})
    dilation_target: str = field(default='auto', metadata={
        'doc': 'observed dilation: auto (isometric unless the coarse soft-assignment field '
               'stretches by more than stretch_threshold; then its own dilation is the prior '
               'and the tangential penalty is off), '
               'isometric (1 everywhere: a prior for surfaces that bend '
               'without stretching, as paper, skin over short times; the point terms still '
               'win where the data demand a stretch; not used with given correspondences, '
               'which fix the stretch themselves) or curvature (K/K\' where both are '
               'reliable, no term elsewhere; noisy on real scans)',
        'choices': _DILATION_TARGETS})
    stretch_threshold: float = field(default=0.15, metadata={
        'doc': 'dilation_target=auto: |median dilation - 1| of the coarse field above which '
               'the surface is taken to stretch', 'range': (0.0, None)})
    soft_stage: bool = field(default=True, metadata={
        'doc': 'coarse stage before the fine levels: a wide field fitted by soft assignments '
               'with an annealed variance (EM-ICP / CPD), for large bends and stretches '
               '(found correspondences only)'})
    soft_gap: float = field(default=2.0, metadata={
        'doc': 'the coarse stage runs when the RMS closest-point gap between the surfaces '
               'exceeds this many sample spacings (nearer surfaces: closest points are right)',
        'range': (0.0, None)})
    soft_preference: float = field(default=0.15, metadata={
        'doc': 'keep the coarse start when its final symmetric point-to-plane distance is '
               'below this fraction of that of the start from no motion', 'range': (0.0, 1.0)})
    soft_tangential: float = field(default=1.0, metadata={
        'doc': 'factor on tangential_weight for the fine levels started from the coarse '
               'field', 'range': (0.0, None)})
    soft_points: int = field(default=2000, metadata={
        'doc': 'points per surface in the coarse soft-assignment stage (random subset)',
        'range': (20, 20000)})
    soft_centres: int = field(default=60, metadata={
        'doc': 'RBF centres of the coarse stage', 'range': (4, 2000)})
    soft_beta: float = field(default=2.0, metadata={
        'doc': 'RBF width of the coarse stage in units of the RMS radius of the before-surface',
        'range': (0.01, 100.0)})
    soft_smoothness: float = field(default=2.0, metadata={
        'doc': 'motion coherence weight of the coarse stage (CPD lambda)',
        'range': (0.0, None)})
    soft_outlier: float = field(default=0.05, metadata={
        'doc': 'uniform outlier weight of the coarse stage (CPD w)', 'range': (0.0, 0.99)})
    soft_iterations: int = field(default=40, metadata={
        'doc': 'EM iterations of the coarse stage', 'range': (1, 1000)})
    soft_floor: float = field(default=1.0, metadata={
        'doc': 'the coarse stage keeps its field from the iteration where the annealed '
               'standard deviation falls to this many sample spacings (0: the last '
               'iteration); below it the soft assignment of independent samplings fits '
               'sampling noise and shrinks the field', 'range': (0.0, 100.0)})
    exact_factor: float = field(default=0.2, metadata={
        'doc': 'skip the fine levels when the coarse stage\'s final sigma is below this '
               'fraction of the sample spacing (the two sets are the same samples, moved)',
        'range': (0.0, 1.0)})
    curve_neighbors: int = field(default=7, metadata={
        'doc': 'neighbours of the parabola fits of a 2-D curve (tangent, normal, curvature)',
        'range': (3, 50)})
    curvature_threshold: float = field(default=0.5, metadata={
        'doc': '|K| (in units of 1/size^2) above which curvature gives the dilation',
        'range': (0.0, None)})
    symmetric: bool = field(default=True, metadata={
        'doc': 'also match after-surface points to the moved before-surface'})
    outlier_factor: float = field(default=3.0, metadata={
        'doc': 'reject pairs farther than this multiple of the median pair distance',
        'range': (1.0, None)})
    soft_neighbors: int = field(default=8, metadata={
        'doc': 'matched point = Gaussian-weighted mean of this many nearest points (1: the '
               'nearest only)', 'range': (1, 64)})
    soft_width: float = field(default=1.0, metadata={
        'doc': 'least width of the soft matching, in sample spacings of the matched surface',
        'range': (0.0, 10.0)})
    k_neighbors: int = field(default=20, metadata={
        'doc': 'neighbours of the local quadric fits (principal frames)', 'range': (6, 200)})
    affine: bool = field(default=False, metadata={
        'doc': 'add an affine part A x + t to the RBF field (off: it favours a squeezed '
               'local minimum under large bending)'})
    zero_motion_check: bool = field(default=True, metadata={
        'doc': 'return no nonrigid motion when the fitted field does not lower the symmetric '
               'point-to-plane distance between the surfaces (found correspondences only): '
               'surfaces that already coincide within the sampling spacing have nothing '
               'for the field to explain but sampling noise'})
    prealign: bool = field(default=False, metadata={
        'doc': 'rigidly pre-align before to after with the core ICP first'})
    seed: int = field(default=0, metadata={
        'doc': 'seed of the random subsets', 'range': (0, None)})

    def __post_init__(self) -> None:
        check_range('motion', self)

    # --------------------------------------------------------------- schema helpers
    @classmethod
    def specs(cls) -> List[ParamSpec]:
        """Flat parameters ``motion.<field>`` with the schema defaults."""
        return section_specs('motion', cls())

    def to_dict(self) -> Dict[str, Any]:
        return section_dict(self)

    def flatten(self) -> Dict[str, Any]:
        """``{'motion.<field>': value}``, the ROS parameter names."""
        return {f'motion.{k}': v for k, v in self.to_dict().items()}

    @classmethod
    def from_dict(cls, values: Optional[Dict[str, Any]] = None) -> 'MotionConfig':
        """Build from ``{'sigma': ...}``, ``{'motion': {...}}`` or ``{'motion.sigma': ...}``."""
        return cls().with_overrides(values or {})

    def with_overrides(self, values: Dict[str, Any]) -> 'MotionConfig':
        """Return a validated copy with (flat or nested, ``motion.``-prefixed or not) values."""
        if not isinstance(values, dict):
            raise ConfigError(f'motion configuration must be a mapping, got '
                              f'{type(values).__name__}')
        flat: Dict[str, Any] = {}
        for k, v in values.items():
            if k == 'motion' and isinstance(v, dict):
                flat.update(v)
            elif isinstance(k, str) and k.startswith('motion.'):
                flat[k[len('motion.'):]] = v
            else:
                flat[k] = v
        return replace_section('motion', self, flat, title='motion')


# --------------------------------------------------------------------------- results
@dataclass
class MotionResult:
    """
    Per-point motion of the before-surface (all arrays have N rows, SI units).

    ``displacement`` is the total motion (rigid pre-alignment included); ``matched`` the
    closest after-surface point to the moved point and ``matched_index`` its row;
    ``residual`` the distance of the moved point to the after-surface along the matched
    point's normal [m]; ``normals``/``r1``/``r2``/``k1``/``k2`` the principal frame and
    curvatures of the before-surface (a 2-D curve: normal, tangent, zeros, curvature,
    zeros); ``dilation`` the modulus of dilation (area ratio, a curve's length ratio,
    1 = no stretch); ``divergence`` the surface divergence of the motion (``dilation - 1``
    to first order); ``normal_residual`` the angle [rad] between the normal predicted by
    the motion gradient and the after-surface normal at the matched point; ``start`` the
    start the fine levels were kept from ('zero': no motion, 'soft': the coarse soft-
    assignment field) and ``stretch`` the coarse field's |median dilation - 1| (None
    without a coarse stage).
    """

    points: Points
    displacement: Points
    matched: Points
    matched_index: IntArray
    residual: FloatArray
    normals: Points
    r1: Points
    r2: Points
    k1: FloatArray
    k2: FloatArray
    dilation: FloatArray
    divergence: FloatArray
    normal_residual: FloatArray
    method: str = 'full'
    iterations: int = 0
    converged: bool = False
    T_after_before: FloatArray = dataclasses.field(default_factory=lambda: np.eye(4))
    time_s: float = 0.0
    num_centres: int = 0
    sigma: float = 0.0
    start: str = 'zero'
    stretch: Optional[float] = None

    @property
    def magnitude(self) -> FloatArray:
        return np.linalg.norm(self.displacement, axis=1)

    @property
    def moved(self) -> Points:
        return self.points + self.displacement

    def summary(self) -> Dict[str, Any]:
        """Return a JSON-ready dict: points, displacement, residual RMS, dilation, time."""
        mag = self.magnitude
        fin = np.isfinite(self.dilation)
        return {
            'points': int(self.points.shape[0]),
            'method': self.method,
            'mean_displacement': float(mag.mean()) if mag.size else 0.0,
            'max_displacement': float(mag.max()) if mag.size else 0.0,
            'residual_rms': float(np.sqrt(np.mean(self.residual ** 2)))
            if self.residual.size else 0.0,
            'dilation_min': float(self.dilation[fin].min()) if fin.any() else float('nan'),
            'dilation_max': float(self.dilation[fin].max()) if fin.any() else float('nan'),
            'normal_residual_mean_deg': float(np.degrees(np.mean(self.normal_residual)))
            if self.normal_residual.size else 0.0,
            'iterations': int(self.iterations),
            'converged': bool(self.converged),
            'centres': int(self.num_centres),
            'sigma': float(self.sigma),
            'start': self.start,
            'stretch': None if self.stretch is None else float(self.stretch),
            'time_s': float(self.time_s),
        }

    def fields(self) -> Dict[str, FloatArray]:
        """Per-point arrays x, y, z, dx, dy, dz, magnitude, dilation, divergence."""
        p, d = self.points, self.displacement
        out = {'x': p[:, 0], 'y': p[:, 1]}
        if p.shape[1] == 3:
            out['z'] = p[:, 2]
        out.update({'dx': d[:, 0], 'dy': d[:, 1]})
        if p.shape[1] == 3:
            out['dz'] = d[:, 2]
        out.update({'magnitude': self.magnitude, 'dilation': self.dilation,
                    'divergence': self.divergence})
        return out


ProgressCallback = Callable[[Dict[str, Any]], None]


# --------------------------------------------------------------------------- estimator
class NonrigidMotion:
    """
    Gaussian-RBF motion field between a before- and an after-surface.

    scikit-learn style: ``__init__`` stores hyperparameters (a :class:`MotionConfig` and/or
    keyword overrides), :meth:`fit` learns ``centres_``, ``weights_``, ``affine_``,
    ``sigma_``, ``T_after_before_`` and ``result_`` (a :class:`MotionResult` for the
    before-points). :meth:`predict` gives the displacement at any points.

    Parameters
    ----------
    config : MotionConfig, dict or None
    callback : callable, optional
        Called after every iteration with a dict (``iteration``, ``iterations``, ``rms``,
        ``smoothness``, ``moved``, ``elapsed_s``).
    **overrides
        Individual :class:`MotionConfig` fields.

    References
    ----------
    Kambhamettu & Goldgof, "Curvature-based approach to point correspondence recovery in
    conformal nonrigid motion", CVGIP: Image Understanding 60(1), 1994.
    Laskov & Kambhamettu, "Curvature-based algorithms for nonrigid motion and
    correspondence estimation", IEEE PAMI 25(10), 2003.

    """

    def __init__(self, config: Any = None, callback: Optional[ProgressCallback] = None,
                 **overrides: Any) -> None:
        self.config = config
        self.callback = callback
        self.overrides = overrides

    # ---------------------------------------------------------------- helpers
    def _config(self) -> MotionConfig:
        cfg = self.config
        if cfg is None:
            cfg = MotionConfig()
        elif isinstance(cfg, dict):
            cfg = MotionConfig.from_dict(cfg)
        elif not isinstance(cfg, MotionConfig):
            raise ConfigError(f'config must be a MotionConfig or a dict, got '
                              f'{type(cfg).__name__}')
        return cfg.with_overrides(self.overrides) if self.overrides else cfg

    @staticmethod
    def _basis(xn: FloatArray, cn: FloatArray, sn: float, affine: bool,
               dirs: Tuple[FloatArray, ...] = ()) -> Tuple[FloatArray, List[FloatArray]]:
        """Basis values (n, K) at normalised points and their derivatives along ``dirs``."""
        diff = xn[:, None, :] - cn[None, :, :]
        phi = np.exp(-np.einsum('nmi,nmi->nm', diff, diff) * (0.5 / sn ** 2))
        n = xn.shape[0]
        b = np.hstack([phi, xn, np.ones((n, 1))]) if affine else phi
        ders = []
        for r in dirs:
            g = phi * (-np.einsum('nmi,ni->nm', diff, r) / sn ** 2)
            if affine:
                g = np.hstack([g, r, np.zeros((n, 1))])
            ders.append(g)
        return b, ders

    def _field_n(self, xn: FloatArray, dirs: Tuple[FloatArray, ...] = ()
                 ) -> Tuple[FloatArray, List[FloatArray]]:
        """Normalised displacement (and its derivatives along ``dirs``), summed over levels."""
        out = np.zeros_like(xn)
        ders = [np.zeros_like(xn) for _ in dirs]
        for s in range(0, xn.shape[0], _CHUNK):
            sl = slice(s, s + _CHUNK)
            for cn, sn, affine, theta in self._levels:
                b, g = self._basis(xn[sl], cn, sn, affine, tuple(r[sl] for r in dirs))
                out[sl] += b @ theta
                for d, gi in zip(ders, g):
                    d[sl] += gi @ theta
        return out, ders

    # ---------------------------------------------------------------- fitting
    def fit(self, before, after, correspondences=None) -> 'NonrigidMotion':
        """
        Estimate the motion field taking ``before`` onto ``after``.

        Parameters
        ----------
        before, after : (N, D), (M, D) arrays
            The surfaces (D = 3) or curves (D = 2) [m]; they may be sampled independently.
        correspondences : (K, 2) int array, 'rows' or None
            Known pairs (before row, after row); ``'rows'`` pairs row i with row i. With
            none, correspondences are found: soft assignments first (coarse stage), then
            closest points both ways (fine levels).

        """
        t0 = time.perf_counter()
        cfg = self._config()
        before, after = _check_surfaces(before, after, cfg.k_neighbors)
        dim = before.shape[1]
        pairs = _check_pairs(correspondences, before.shape[0], after.shape[0])
        rng = np.random.default_rng(cfg.seed)
        self.config_ = cfg
        self.dim_ = dim

        # Rigid pre-alignment (core ICP), then everything in a normalised frame.
        T = np.eye(dim + 1)
        if cfg.prealign:
            T = _prealign(before, after, pairs)
        self.T_after_before_ = T
        aligned = before @ T[:dim, :dim].T + T[:dim, dim]
        mu = aligned.mean(axis=0)
        scale = float(np.sqrt(np.mean(np.sum((aligned - mu) ** 2, axis=1))))
        if not scale > 0:
            raise ValueError('`before` has zero extent')
        self._mu, self._scale = mu, scale
        bn = (aligned - mu) / scale
        an = (after - mu) / scale

        # Surface geometry and the RBF centres (farthest-point subset).
        b_tree, a_tree = cKDTree(bn), cKDTree(an)
        nb, na = bn.shape[0], an.shape[0]
        fit_b = _subset(rng, nb, cfg.max_fit_points)
        fit_a = _subset(rng, na, cfg.max_fit_points)
        a_normals = np.full((na, dim), np.nan)
        a_gauss = np.full(na, np.nan)

        def after_frames(idx: IntArray) -> Tuple[FloatArray, FloatArray]:
            """After-surface normals and intrinsic curvatures, computed once per row."""
            need = np.unique(idx[np.isnan(a_gauss[idx])])
            if need.size:
                fr = local_frames(an, cfg.k_neighbors, query=need, tree=a_tree,
                                  curve_k=cfg.curve_neighbors)
                a_normals[need] = fr.normals
                a_gauss[need] = fr.gauss
            return a_normals[idx], a_gauss[idx]

        order = _farthest_points(bn, cfg.max_centres, rng)
        levels = _level_plan(bn[order], cfg, scale)

        # Fixed quantities at the before fit points (or at the given pairs).
        pairs_fit = None
        if pairs is not None:
            pairs_fit = pairs[_subset(rng, pairs.shape[0], cfg.max_fit_points)]
            fit_b = pairs_fit[:, 0]
        fb = local_frames(bn, cfg.k_neighbors, query=fit_b, tree=b_tree,
                          curve_k=cfg.curve_neighbors)
        tans = fb.tangents
        pb = bn[fit_b]
        kb = fb.gauss
        # Surface area per sample (squared distance to the k-th neighbour), of the after
        # surface and of the before fit points (a curve: length, the distance itself).
        kk = min(max(cfg.soft_neighbors, 2), 64)
        da = a_tree.query(an, k=min(kk + 1, na))[0]
        db = cKDTree(pb).query(pb, k=min(kk + 1, pb.shape[0]))[0]
        a_area, b_area = da[:, -1] ** (dim - 1), db[:, -1] ** (dim - 1)
        a_floor = cfg.soft_width ** 2 * float(np.mean(da[:, 1] ** 2))
        b_floor = cfg.soft_width ** 2 * float(np.mean(db[:, 1] ** 2))
        n_iter = cfg.iterations if pairs is None else min(cfg.iterations, 10)

        def fine(init_levels, fixed, dil_weight, tan_weight, delta_prior, start,
                 first=0, last=None, it0=0):
            """Fine levels ``first:last`` from ``init_levels`` (closest points, both ways)."""
            out_levels = list(init_levels)
            converged = False
            per_level = max(1, -(-n_iter // max(len(levels), 1)))
            anneal = -(-cfg.anneal_iterations // max(len(levels), 1))
            total = 0
            hist: List[Dict[str, Any]] = []
            for li in range(first, len(levels) if last is None else last):
                m, sn = levels[li]
                cn = bn[order[:m]]
                affine = cfg.affine and li == 0
                K = m + ((dim + 1) if affine else 0)
                theta = np.zeros((K, dim))
                Bb, Gs = self._basis(pb, cn, sn, affine, tans)
                Gcc = np.exp(-np.sum((cn[:, None, :] - cn[None, :, :]) ** 2, axis=2)
                             * (0.5 / sn ** 2))
                prev = pb + fixed[0]
                # tangential targets: see the penalty below (fixed within the level)
                cancel = still if li >= cfg.tangential_levels else 0.0
                tan_targets = [-cancel * np.einsum('ni,ni->n', r, fixed[0]) for r in tans]
                level_converged = False
                # Point-to-point decays over the levels only for found correspondences: given
                # pairs carry real tangential information.
                frac = li / (len(levels) - 1) if len(levels) > 1 and pairs is None else 0.0
                w_pt = cfg.point_weight * (cfg.point_weight_final / max(cfg.point_weight, 1e-12)
                                           ) ** frac if cfg.point_weight > 0 else 0.0
                for it in range(per_level):
                    lam = _annealed(cfg, it, anneal)
                    moved = pb + fixed[0] + Bb @ theta
                    # -- correspondences
                    if pairs is None:
                        d, qi = a_tree.query(moved)
                    else:
                        qi = pairs_fit[:, 1]
                        d = np.linalg.norm(moved - an[qi], axis=1)
                    keep = d <= cfg.outlier_factor * max(float(np.median(d)), 1e-12) + 1e-12
                    if pairs is not None:
                        keep[:] = True
                    if keep.sum() < 4:
                        raise RegistrationError(f'only {int(keep.sum())} correspondences left; '
                                                'the surfaces do not overlap')
                    n_after, k_after = after_frames(qi)
                    q = an[qi] if pairs is not None else _soft_target(
                        a_tree, an, moved, d, cfg.soft_neighbors, a_area, a_floor)
                    H = np.zeros((dim * K, dim * K))
                    rhs = np.zeros(dim * K)
                    wk = keep / keep.sum()
                    base = pb + fixed[0]
                    # Closeness of corresponding points (forward).
                    _add_point_to_point(H, rhs, Bb, q - base, w_pt * wk)
                    _add_kron(H, rhs, [(Bb, n_after)], np.einsum('ni,ni->n', n_after, q - base),
                              cfg.plane_weight * wk)
                    Js = [f + G @ theta for f, G in zip(fixed[1:], Gs)]
                    # Normal relationship.
                    if cfg.normal_weight > 0:
                        _add_normal_terms(H, rhs, cfg, Gs, fb, fixed, n_after, wk)
                    # Modulus of dilation vs divergence.
                    if dil_weight > 0 and (pairs is None or cfg.dilation_target
                                           not in ('isometric', 'auto')):
                        delta_obs, wd = _observed_dilation(cfg, kb, k_after, delta_prior, wk)
                        if wd.any():
                            _add_dilation_terms(H, rhs, cfg.method, dil_weight, Gs, fb, fixed,
                                                theta, Js, delta_obs, wd)
                    # Closeness (reverse): after points to the moved before fit points.
                    if cfg.symmetric and pairs is None:
                        m_tree = cKDTree(moved)
                        qa = an[fit_a]
                        dr, bi = m_tree.query(qa)
                        if cfg.soft_neighbors > 1:
                            # reverse soft target: the moved before fit points near each
                            # after point
                            qa = qa + (moved[bi] - _soft_target(
                                m_tree, moved, qa, dr, cfg.soft_neighbors, b_area, b_floor))
                        keep_r = dr <= (cfg.outlier_factor * max(float(np.median(dr)), 1e-12)
                                        + 1e-12)
                        wr = keep_r / max(keep_r.sum(), 1)
                        n_a, _ = after_frames(fit_a)
                        Br = Bb[bi]
                        _add_point_to_point(H, rhs, Br, qa - base[bi], w_pt * wr)
                        _add_kron(H, rhs, [(Br, n_a)], np.einsum('ni,ni->n', n_a, qa - base[bi]),
                                  cfg.plane_weight * wr)
                    # Tangential sliding of this level's increment (found correspondences only:
                    # given pairs do constrain the tangential motion).
                    w_tan = tan_weight * (1.0 if li >= cfg.tangential_levels
                                          else cfg.coarse_tangential * still)
                    # Where the surfaces are still, the penalty is on the tangential part of
                    # the whole motion, so that a finer level cancels what the wide kernels
                    # of the coarser ones carried there from a moving region; elsewhere on
                    # this level's increment.
                    if np.any(w_tan > 0) and pairs is None:
                        for r, tgt in zip(tans, tan_targets):
                            _add_kron(H, rhs, [(Bb, r)], tgt, w_tan * wk)
                    # Still prior: no motion at all where the data demand none.
                    if cfg.still_weight > 0 and pairs is None:
                        _add_point_to_point(H, rhs, Bb, -fixed[0], cfg.still_weight * still * wk)
                    # Smoothness (RKHS norm of this level's weights) and a tiny ridge.
                    H4 = H.reshape(K, dim, K, dim)
                    for a in range(dim):
                        H4[:m, a, :m, a] += lam * Gcc
                    H[np.diag_indices_from(H)] += 1e-9 * (1.0 + np.abs(np.diag(H)).max())
                    try:
                        sol = linalg.solve(H, rhs, assume_a='pos')
                    except (linalg.LinAlgError, ValueError):
                        sol = linalg.lstsq(H, rhs)[0]
                    theta = sol.reshape(K, dim)
                    moved_new = pb + fixed[0] + Bb @ theta
                    step = float(np.max(np.linalg.norm(moved_new - prev, axis=1)))
                    prev = moved_new
                    rms = float(np.sqrt(np.mean(d[keep] ** 2)))
                    total += 1
                    info = {'iteration': it0 + total, 'iterations': per_level * len(levels),
                            'level': li + 1, 'levels': len(levels), 'sigma': sn * scale,
                            'rms': rms * scale, 'smoothness': lam, 'moved': step * scale,
                            'inliers': int(keep.sum()), 'start': start,
                            'elapsed_s': time.perf_counter() - t0}
                    hist.append(info)
                    if self.callback is not None:
                        self.callback(dict(info))
                    if it >= anneal and step < cfg.tolerance:
                        level_converged = True
                        break
                out_levels.append((cn, sn, affine, theta))
                fixed = [fixed[0] + Bb @ theta] + [f + G @ theta for f, G in zip(fixed[1:], Gs)]
                converged = level_converged
            return out_levels, fixed, converged, total, hist

        # Where the surfaces already coincide (the zero-motion point-to-plane distance,
        # averaged over ``still_neighbors`` fit points, within that between neighbouring
        # samples of the after-surface itself) the data do not demand any motion
        # (``still`` ~ 1): the still prior holds the whole motion at zero there and the
        # coarse levels' tangential motion is penalised, so a localised motion (a smile)
        # does not drag the rest of an unevenly sampled surface along, while moving regions
        # keep their freedom. The neighbourhood is wide because a surface moving along
        # itself (the real face pair) has points whose own distance is small. Surfaces only
        # (a curve has no such term).
        still = np.zeros(pb.shape[0])
        if (cfg.coarse_tangential > 0 or cfg.still_weight > 0) and pairs is None and dim == 3:
            _, q0 = a_tree.query(pb)
            n0, _ = after_frames(q0)
            d_point = np.abs(np.einsum('ni,ni->n', pb - an[q0], n0))
            _, nb_idx = cKDTree(pb).query(pb, k=min(cfg.still_neighbors, pb.shape[0]))
            d0 = d_point[nb_idx].mean(axis=1)
            # the same distance between two independent samples of the after-surface
            # itself (noise and curvature over a sample spacing)
            own = fit_a[:1000]
            q1 = a_tree.query(an[own], k=2)[1][:, 1]
            n1, _ = after_frames(q1)
            noise = np.abs(np.einsum('ni,ni->n', an[own] - an[q1], n1))
            tau = max(cfg.still_factor * float(np.mean(noise)), 1e-12)
            still = np.exp(-0.5 * (d0 / tau) ** 2)
        history: List[Dict[str, Any]] = []
        zero_fixed = [np.zeros_like(pb) for _ in range(1 + len(tans))]
        self.stretch_ = None
        self.gap_ = _gap_ratio(pb, an, a_tree, fit_a, da[:, 1])
        # Starts of the fine levels: no motion and, for surfaces farther apart than a few
        # sample spacings (closest points are wrong there), a coarse field fitted by soft
        # assignments with an annealed variance. The start whose result lies closer to the
        # after-surface (symmetric point-to-plane distance) is kept.
        starts = []
        if cfg.soft_stage and pairs is None and self.gap_ > cfg.soft_gap:
            level, n_soft, s2, spacing = _soft_stage(bn, an, rng, cfg)
            history.append({'soft_stage': True, 'iterations': n_soft,
                            'sigma_final': float(np.sqrt(s2)) * scale,
                            'spacing': spacing * scale, 'elapsed_s': time.perf_counter() - t0})
            self._levels = [level]
            disp, ders = self._field_n(pb, tans)
            soft_fixed = [disp] + list(ders)
            # Automatic priors: the coarse field says whether the surface stretches. The
            # median, not each point: the soft field's local dilation is noisy (about +-15 %
            # on an isometric bend), its median within 3 %.
            _, d_soft = moved_normals([t + j for t, j in zip(tans, ders)])
            self.stretch_ = float(abs(np.median(d_soft) - 1.0))
            dil_w, tan_w, prior = cfg.dilation_weight, cfg.tangential_weight, None
            if cfg.dilation_target == 'auto' and self.stretch_ > cfg.stretch_threshold:
                # A stretching surface must not be held isometric (nor its sliding damped):
                # the coarse field's own dilation is the prior instead.
                prior, tan_w = np.clip(d_soft, 0.25, 4.0), 0.0
            if np.sqrt(s2) < cfg.exact_factor * spacing:
                # The soft assignment converged far below the sample spacing: the after
                # samples are the moved before samples, one to one, and the closest-point
                # levels (made for independent samplings) could only add sampling noise.
                levels = []
            else:
                starts.append(('zero', [], zero_fixed, cfg.dilation_weight,
                               cfg.tangential_weight, None))
            starts.insert(0, ('soft', [level], soft_fixed, dil_w,
                              tan_w * cfg.soft_tangential, prior))
        else:
            starts.append(('zero', [], zero_fixed, cfg.dilation_weight, cfg.tangential_weight,
                           None))
        self.fine_levels_ = len(levels)
        # With two starts, both run the coarser levels (few centres, cheap) and only the
        # chosen one the finest.
        results = {}
        split = max(len(levels) - 1, 1) if len(starts) > 1 else len(levels)
        for start, init, fixed0, dil_w, tan_w, prior in starts:
            out = fine(init, fixed0, dil_w, tan_w, prior, start, 0, split)
            d_out = (_symmetric_plane_distance(pb, fb, out[1], a_tree, an, fit_a, after_frames)
                     if len(starts) > 1 else 0.0)
            history.append({'start': start, 'distance': d_out * scale})
            results[start] = (d_out, out, (dil_w, tan_w, prior))
        # The soft assignment of independent samplings is biased along the surface (the
        # shrinking of CPD's mixture), so its start is kept only where the fine levels from
        # no motion clearly failed to reach the after-surface (a squeezed local minimum), or
        # where the surface stretches (the start from no motion is held isometric).
        self.start_ = 'zero' if 'zero' in results else 'soft'
        if 'soft' in results and 'zero' in results and (
                results['soft'][0] < cfg.soft_preference * results['zero'][0]
                or (self.stretch_ > cfg.stretch_threshold
                    and results['soft'][0] < results['zero'][0])):
            self.start_ = 'soft'
        self._levels, fixed, converged, total, hist = results[self.start_][1]
        history.extend(hist)
        if split < len(levels):
            dil_w, tan_w, prior = results[self.start_][2]
            self._levels, fixed, converged, more, hist = fine(
                self._levels, fixed, dil_w, tan_w, prior, self.start_, split, it0=total)
            total += more
            history.extend(hist)
        # The field is kept only if it lowers the symmetric point-to-plane distance by more
        # than the margin (``zero_motion_check``); otherwise it explains sampling noise.
        self.zero_motion_ = False
        check = cfg.zero_motion_check and pairs is None
        if check:
            zero = [np.zeros_like(pb)] * (1 + len(tans))
            d_zero = _symmetric_plane_distance(pb, fb, zero, a_tree, an, fit_a, after_frames)

        def explains(fixed_now) -> bool:
            d_fit = _symmetric_plane_distance(pb, fb, fixed_now, a_tree, an, fit_a,
                                              after_frames)
            history.append({'zero_motion_check': True, 'distance_fit': d_fit * scale,
                            'distance_zero': d_zero * scale})
            return bool(d_fit < (1.0 - cfg.zero_motion_margin) * d_zero)

        self.zero_motion_ = check and not explains(fixed)
        # Second still test, from the fitted field: where it does not lower the local
        # distance between the surfaces, it moves them by fitting sampling noise. The
        # finest level (narrow kernels, so the moving region keeps its motion) is fitted
        # again with the still prior there too, and checked again.
        if (not self.zero_motion_ and cfg.still_gain > 0 and cfg.still_weight > 0
                and still.any() and len(levels) > 0):
            gained = _still_from_gain(pb, fixed[0], d0, nb_idx, levels[-1][1],
                                      cfg.still_gain, a_tree, an, after_frames)
            if np.mean(gained > still + 0.1) > 0.01:
                still = np.maximum(still, gained)
                dil_w, tan_w, prior = results[self.start_][2]
                self._levels = self._levels[:-1]
                disp, ders = self._field_n(pb, tans)
                self._levels, fixed, converged, more, hist = fine(
                    self._levels, [disp] + list(ders), dil_w, tan_w, prior, self.start_,
                    len(levels) - 1, it0=total)
                total += more
                history.append({'still_refit': True, 'points': int(np.sum(gained > 0.5))})
                history.extend(hist)
                self.zero_motion_ = check and not explains(fixed)
        if self.zero_motion_:
            self._levels = [(cn, sn, affine, np.zeros_like(theta))
                            for cn, sn, affine, theta in self._levels]
        self.n_iter_ = total
        self.converged_ = converged
        self.history_ = history
        self.sigma_ = self._levels[-1][1] * scale
        self.sigmas_ = np.array([lv[1] * scale for lv in self._levels])
        # All levels' centres and weights [m]; centre j has width sigmas_[level_of_centre_[j]].
        self.centres_ = np.vstack([lv[0] for lv in self._levels]) * scale + mu
        self.weights_ = np.vstack([lv[3][:lv[0].shape[0]] for lv in self._levels]) * scale
        self.level_of_centre_ = np.concatenate(
            [np.full(lv[0].shape[0], i) for i, lv in enumerate(self._levels)])
        self.affine_ = None
        if cfg.affine:
            lv_aff = next(lv for lv in self._levels if lv[2])
            cn0, _, _, theta0 = lv_aff
            m0 = cn0.shape[0]
            A = theta0[m0:m0 + dim].T                # V_aff(xn) = A xn + t
            t = theta0[m0 + dim] * scale - A @ mu    # in metres, aligned frame
            self.affine_ = (A, t)
        self.result_ = self._evaluate(before, aligned, bn, an, a_tree, cfg, t0)
        return self

    def _evaluate(self, before, aligned, bn, an, a_tree, cfg, t0) -> MotionResult:
        """Per-point outputs for every before-point, in chunks."""
        n, dim = bn.shape
        frames = local_frames(bn, cfg.k_neighbors, curve_k=cfg.curve_neighbors)
        tans = frames.tangents
        disp_n, Js = self._field_n(bn, tans)
        pred_n, dil = moved_normals([t + j for t, j in zip(tans, Js)])
        div = sum(np.einsum('ni,ni->n', t, j) for t, j in zip(tans, Js))
        moved_n = bn + disp_n
        _, qi = a_tree.query(moved_n)
        n_after = np.empty((n, dim))
        for s in range(0, n, _CHUNK * 4):
            idx = qi[s:s + _CHUNK * 4]
            uniq, inv = np.unique(idx, return_inverse=True)
            fr = local_frames(an, cfg.k_neighbors, query=uniq, tree=a_tree,
                              curve_k=cfg.curve_neighbors)
            n_after[s:s + _CHUNK * 4] = fr.normals[inv.ravel()]
        resid = np.abs(np.einsum('ni,ni->n', moved_n - an[qi], n_after)) * self._scale
        cosang = np.abs(np.einsum('ni,ni->n', pred_n, n_after))
        moved = moved_n * self._scale + self._mu
        R = self.T_after_before_[:dim, :dim]
        r2 = tans[1] @ R if dim == 3 else np.zeros_like(before)
        return MotionResult(
            points=before, displacement=moved - before,
            matched=an[qi] * self._scale + self._mu, matched_index=qi, residual=resid,
            normals=frames.normals @ R, r1=tans[0] @ R, r2=r2,
            k1=frames.k1 / self._scale, k2=frames.k2 / self._scale,
            dilation=dil, divergence=div,
            normal_residual=np.arccos(np.clip(cosang, 0.0, 1.0)),
            method=cfg.method, iterations=self.n_iter_, converged=self.converged_,
            T_after_before=self.T_after_before_, time_s=time.perf_counter() - t0,
            num_centres=int(sum(lv[0].shape[0] for lv in self._levels)),
            sigma=float(self.sigma_), start=self.start_, stretch=self.stretch_)

    # ---------------------------------------------------------------- prediction
    def _check_fitted(self) -> None:
        if not hasattr(self, '_levels') or not hasattr(self, 'result_'):
            raise RuntimeError('NonrigidMotion is not fitted yet; call fit(before, after)')

    def predict(self, points) -> Points:
        """Return the displacement [m] at points of the before-frame (after ~ x + v(x))."""
        self._check_fitted()
        x = np.asarray(points, dtype=np.float64)
        dim = self.dim_
        if x.ndim != 2 or x.shape[1] != dim:
            raise ValueError(f'Expected `points` to have shape (N, {dim}), got {x.shape}')
        T = self.T_after_before_
        xa = x @ T[:dim, :dim].T + T[:dim, dim]
        return xa + self._field_n((xa - self._mu) / self._scale)[0] * self._scale - x

    def transform(self, points) -> Points:
        """Return the moved points ``x + predict(x)``."""
        return np.asarray(points, dtype=np.float64) + self.predict(points)

    def fit_transform(self, before, after, correspondences=None) -> Points:
        return self.fit(before, after, correspondences=correspondences).result_.moved


def analyze_motion(before_points, after_points, config: Any = None,
                   correspondences=None,
                   callback: Optional[ProgressCallback] = None) -> MotionResult:
    """
    One call: fit the motion of ``before_points`` onto ``after_points``.

    ``config`` is a :class:`MotionConfig`, a dict of (``motion.``-prefixed or plain) field
    values, or None for the defaults.
    """
    return NonrigidMotion(config, callback=callback).fit(
        before_points, after_points, correspondences=correspondences).result_


# --------------------------------------------------------------------------- internals
def _annealed(cfg: MotionConfig, it: int, n: int) -> float:
    """Geometric decay of the smoothness weight over the first ``n`` iterations of a level."""
    if n <= 0 or it >= n or cfg.smoothness_start <= 0:
        return cfg.smoothness
    lo, hi = max(cfg.smoothness, 1e-12), max(cfg.smoothness_start, cfg.smoothness, 1e-12)
    return float(hi * (lo / hi) ** (it / n))


def _level_plan(centres: FloatArray, cfg: MotionConfig, scale: float
                ) -> List[Tuple[int, float]]:
    """
    Coarse-to-fine levels ``(centre count, normalised sigma)``, coarsest first.

    Level ``l`` of ``L`` uses the first ``M / 4^(L-1-l)`` farthest-point centres (a
    farthest-point prefix is itself an even coarser sampling, about twice the spacing per
    level on a surface) and a width ``sigma_factor`` times their mean spacing (or the given
    sigma doubled per coarser level). Each level fits the motion the coarser ones left, so
    a large smooth bend is taken by wide kernels first, as the annealing of coherent point
    drift (Myronenko & Song 2010, sec. 7) achieves with a shrinking correspondence width.
    """
    m_all = centres.shape[0]
    plan = []
    for lvl in range(cfg.scales - 1, -1, -1):
        m = min(m_all, max(16, int(round(m_all / 4 ** lvl))))
        if plan and m < 1.5 * plan[-1][0]:
            continue
        if cfg.sigma > 0:
            sn = cfg.sigma / scale * 2.0 ** lvl
        else:
            d, _ = cKDTree(centres[:m]).query(centres[:m], k=2)
            sn = cfg.sigma_factor * float(np.mean(d[:, 1]))
        plan.append((m, sn))
    return plan


def _soft_target(tree: cKDTree, pts: FloatArray, x: FloatArray, d1: FloatArray,
                 k: int, area: FloatArray, floor: float) -> FloatArray:
    """
    Gaussian-weighted mean of the ``k`` nearest ``pts`` of each ``x`` (sparse E-step).

    The width is the RMS nearest distance, but not below ``floor`` (the squared sample
    spacing of ``pts``), so the target keeps the grip of the nearest point at large offsets
    while near convergence it averages over the samples rather than snapping each point
    onto one of them, a tangential noise of half the spacing (the
    soft assignment of coherent point drift, Myronenko & Song 2010, eq. (7), restricted to
    k neighbours). Each point is weighted by the surface area it represents (``area``), so
    that the mean is not drawn towards densely sampled parts: with a sampling density that
    varies over the surface the nearest point is biased up the density gradient, which
    would show as a tangential drift of a motionless surface.
    """
    if k <= 1:
        return pts[tree.query(x)[1]]
    d, idx = tree.query(x, k=k)
    s2 = max(float(np.mean(d1 ** 2)), floor, 1e-24)
    w = np.exp(-0.5 * (d ** 2 - d[:, :1] ** 2) / s2) * area[idx]
    w /= w.sum(axis=1, keepdims=True)
    return np.einsum('nk,nki->ni', w, pts[idx])


def _still_from_gain(pb: FloatArray, disp: FloatArray, d_zero: FloatArray, nb_idx: IntArray,
                     sigma: float, gain: float, a_tree: cKDTree, an: FloatArray,
                     after_frames: Callable) -> FloatArray:
    """
    Stillness (0..1) of each fit point from what the fitted motion ``disp`` gains.

    The gain is the ratio of the neighbourhood-mean forward point-to-plane distance with the
    motion to that without it (``d_zero``, the first still test's): stillness 1 at ratio
    >= 1 - gain, 0 at ratio <= 1 - 2 gain. Fit points within ``sigma / 2`` (the finest RBF
    width) of a moving one (stillness < 0.5) are not held still, rising to full stillness at
    ``sigma``, so that the prior does not pull on the border of the moving region.
    """
    def distance(x):
        _, q = a_tree.query(x)
        n_q, _ = after_frames(q)
        return np.abs(np.einsum('ni,ni->n', x - an[q], n_q))

    ratio = distance(pb + disp)[nb_idx].mean(axis=1) / np.maximum(d_zero, 1e-12)
    s = np.clip((ratio - (1.0 - 2.0 * gain)) / gain, 0.0, 1.0)
    moving = s < 0.5
    if moving.any():
        d = cKDTree(pb[moving]).query(pb)[0]
        s *= np.clip(2.0 * d / sigma - 1.0, 0.0, 1.0)
    return s


def _soft_stage(bn: FloatArray, an: FloatArray, rng: np.random.Generator,
                cfg: MotionConfig) -> Tuple[Tuple[FloatArray, float, bool, FloatArray],
                                            int, float]:
    """
    Coarse level by soft assignment (:func:`.nonrigid_soft.soft_assignment_field`).

    Subsets of ``soft_points`` points per surface, ``soft_centres`` farthest-point centres
    of width ``soft_beta`` (in units of the RMS radius of the before-surface, as CPD's beta
    on normalised data) and motion coherence ``soft_smoothness`` (CPD's lambda). Returns the
    level ``(centres, width, affine=False, weights)``, the iterations, the final variance and
    the mean sample spacing of the after subset.
    """
    xs = bn[_subset(rng, bn.shape[0], cfg.soft_points)]
    ys = an[_subset(rng, an.shape[0], cfg.soft_points)]
    cn = xs[_farthest_points(xs, cfg.soft_centres, rng)]
    spacing = float(np.mean(cKDTree(ys).query(ys, k=2)[0][:, 1]))
    W, s2, n_it, W_kept, s2_kept = soft_assignment_field(
        xs, ys, cn, cfg.soft_beta, cfg.soft_smoothness, outlier=cfg.soft_outlier,
        iterations=cfg.soft_iterations, keep_sigma=cfg.soft_floor * spacing)
    if not np.sqrt(s2) < cfg.exact_factor * spacing:
        # Independent samplings: the field where the annealed variance reached the
        # spacing (below it the mixture shrinks the surface; the fine levels go on).
        W, s2 = W_kept, s2_kept
    return (cn, cfg.soft_beta, False, W), n_it, s2, spacing


def _gap_ratio(pb, an, a_tree, fit_a, spacing_a) -> float:
    """RMS closest-point distance between the surfaces (both ways) in sample spacings."""
    d1 = a_tree.query(pb)[0]
    d2 = cKDTree(pb).query(an[fit_a])[0]
    sp = max(float(np.mean(spacing_a)), 1e-12)
    return float(np.sqrt(np.mean(np.r_[d1, d2] ** 2))) / sp


def _symmetric_plane_distance(pb, fb, fixed, a_tree, an, fit_a, after_frames) -> float:
    """
    Mean symmetric point-to-plane distance of the moved before fit points and the after one.

    Forward: moved point to its nearest after point along that point's normal; reverse:
    after fit point to its nearest moved point along the moved normal ``(r1 + J r1) x
    (r2 + J r2)`` (a curve: the moved tangent turned by 90 degrees). Unlike the
    closest-point distance it does not reward sliding the samples of one surface onto those
    of the other (the tangential offset of independent samples).
    """
    moved = pb + fixed[0]
    _, qi = a_tree.query(moved)
    n_after, _ = after_frames(qi)
    fwd = np.abs(np.einsum('ni,ni->n', moved - an[qi], n_after))
    n_moved, _ = moved_normals([t + j for t, j in zip(fb.tangents, fixed[1:])])
    qa = an[fit_a]
    _, bi = cKDTree(moved).query(qa)
    rev = np.abs(np.einsum('ni,ni->n', qa - moved[bi], n_moved[bi]))
    return float(fwd.mean() + rev.mean())


def _observed_dilation(cfg, kb, k_after, delta_prior, wk):
    """Observed modulus of dilation and the weight of its term at each fit point."""
    delta_obs = np.ones(kb.shape[0]) if delta_prior is None else delta_prior
    wd = wk
    if cfg.dilation_target == 'curvature':
        # Homothetic relation K' = K / delta where both curvatures are reliable;
        # elsewhere the curvature says nothing about the stretch (no term).
        ok = ((np.abs(kb) > cfg.curvature_threshold)
              & (np.abs(k_after) > cfg.curvature_threshold)
              & (np.sign(kb) == np.sign(k_after)))
        delta_obs = np.ones(kb.shape[0])
        delta_obs[ok] = np.clip(kb[ok] / k_after[ok], 0.5, 2.0)
        wd = wk * ok
    return delta_obs, wd


def _add_normal_terms(H, rhs, cfg, Gs, fb, fixed, n_after, wk) -> None:
    """Add the normal relationship of the after-surface normal and the motion gradient."""
    n_obs = n_after.copy()
    for G, r, Jf in zip(Gs, fb.tangents, fixed[1:]):
        if cfg.method == 'full':
            # n'_obs . (r + J r) = 0: sign-invariant, exact for any motion.
            target = -np.einsum('ni,ni->n', n_obs, r + Jf)
            m = n_obs
        else:
            # First order: n'_obs . r = -(n . J r), with n'_obs on n's side.
            n_obs[np.einsum('ni,ni->n', n_obs, fb.normals) < 0] *= -1
            target = -np.einsum('ni,ni->n', n_obs, r) - np.einsum('ni,ni->n', fb.normals, Jf)
            m = fb.normals
        _add_kron(H, rhs, [(G, m)], target, cfg.normal_weight * wk)


def _add_dilation_terms(H, rhs, method, weight, Gs, fb, fixed, theta, Js, delta_obs,
                        wk) -> None:
    """Modulus of dilation of the motion against the observed one."""
    if method == 'full':
        # Gauss-Newton on |X'_1 x X'_2| = delta_obs (a curve: |X'_1|), linearised at the
        # current field.
        delta0, ms = dilation_gradients([r + J for r, J in zip(fb.tangents, Js)])
        lin = sum(np.einsum('ni,ni->n', G @ theta, m) for G, m in zip(Gs, ms))
        _add_kron(H, rhs, list(zip(Gs, ms)), delta_obs - delta0 + lin, weight * wk)
    else:
        # Small deformation: delta ~ 1 + div V = 1 + r1.J r1 + r2.J r2 (a curve: t.J t).
        div_fixed = sum(np.einsum('ni,ni->n', r, f) for r, f in zip(fb.tangents, fixed[1:]))
        _add_kron(H, rhs, list(zip(Gs, fb.tangents)), delta_obs - 1.0 - div_fixed,
                  weight * wk)


def _add_point_to_point(H, rhs, B, target, w) -> None:
    """sum_i w_i |Theta^T b_i - target_i|^2: the same (K x K) Gram on each axis."""
    K = B.shape[1]
    dim = target.shape[1]
    Bw = B * w[:, None]
    gram = Bw.T @ B
    H4 = H.reshape(K, dim, K, dim)
    for a in range(dim):
        H4[:, a, :, a] += gram
    rhs.reshape(K, dim)[:] += Bw.T @ target


def _add_kron(H, rhs, terms, target, w) -> None:
    """sum_i w_i (sum_p kron(g_pi, m_pi) . vec(Theta) - target_i)^2 with dense rows."""
    n, K = terms[0][0].shape
    dim = terms[0][1].shape[1]
    rows = np.zeros((n, K, dim))
    for g, m in terms:
        rows += g[:, :, None] * m[:, None, :]
    rows = rows.reshape(n, dim * K)
    rw = rows * w[:, None]
    H += rw.T @ rows
    rhs += rw.T @ target


def _check_surfaces(before, after, k: int) -> Tuple[Points, Points]:
    """Validate both point sets: (N, 3) surfaces or (N, 2) curves, of the same dimension."""
    out = []
    for a, name in ((before, 'before'), (after, 'after')):
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] not in (2, 3):
            raise ValueError(f'Expected `{name}` to have shape (N, 3) (a surface) or (N, 2) '
                             f'(a curve), got {a.shape}')
        out.append(a)
    b, a = out
    if b.shape[1] != a.shape[1]:
        raise ValueError(f'Expected `before` to have shape (N, {a.shape[1]}) like `after`, '
                         f'got {b.shape}')
    for arr, name in ((b, 'before'), (a, 'after')):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f'`{name}` contains NaN or infinite values')
        need = max(k, 10) if arr.shape[1] == 3 else 10
        if arr.shape[0] < need:
            raise ValueError(f'`{name}` has {arr.shape[0]} points; at least {need} are needed'
                             + (f' (k_neighbors={k})' if arr.shape[1] == 3 else ''))
    return b, a


def _check_pairs(pairs, nb: int, na: int) -> Optional[IntArray]:
    if pairs is None:
        return None
    if isinstance(pairs, str):
        if pairs != 'rows':
            raise ValueError(f"correspondences must be a (K, 2) index array or 'rows', "
                             f'got {pairs!r}')
        if nb != na:
            raise ValueError(f"correspondences='rows' needs surfaces of equal size, got "
                             f'{nb} and {na} points')
        return np.repeat(np.arange(nb)[:, None], 2, axis=1)
    p = np.asarray(pairs)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
        raise ValueError(f'Expected `correspondences` to have shape (K, 2), got {p.shape}')
    if p.dtype.kind == 'f':
        if not np.all(np.isfinite(p)) or np.any(p != np.round(p)):
            raise ValueError('`correspondences` must hold integer row indices')
    elif p.dtype.kind not in 'iu':
        raise ValueError(f'`correspondences` must hold integer row indices, got {p.dtype}')
    p = p.astype(np.intp)
    if p.min() < 0 or p[:, 0].max() >= nb or p[:, 1].max() >= na:
        raise ValueError(f'`correspondences` indices out of range (before has {nb} points, '
                         f'after {na})')
    if p.shape[0] < 4:
        raise ValueError(f'need at least 4 correspondences, got {p.shape[0]}')
    return p


def _subset(rng: np.random.Generator, n: int, k: int) -> IntArray:
    if n <= k:
        return np.arange(n)
    return np.sort(rng.choice(n, size=k, replace=False))


def _farthest_points(x: FloatArray, m: int, rng: np.random.Generator) -> IntArray:
    """Farthest-point sampling (on a random subset of at most 20000 points)."""
    pool = _subset(rng, x.shape[0], 20000)
    xp = x[pool]
    m = min(m, xp.shape[0])
    chosen = np.empty(m, dtype=np.intp)
    chosen[0] = int(np.argmin(np.sum((xp - xp.mean(axis=0)) ** 2, axis=1)))
    dist = np.sum((xp - xp[chosen[0]]) ** 2, axis=1)
    for i in range(1, m):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.sum((xp - xp[chosen[i]]) ** 2, axis=1))
    return pool[chosen]


def _prealign(before: Points, after: Points, pairs: Optional[IntArray]) -> FloatArray:
    """T_after_before by the core ICP (or by the closed-form SVD solver on known pairs)."""
    dim = before.shape[1]
    if dim == 2:
        if pairs is None:
            raise ValueError('prealign of 2-D curves needs correspondences (the core ICP '
                             'registers 3-D surfaces)')
        pad = np.zeros((pairs.shape[0], 1))
        T3 = closed_form_solve('svd', np.hstack([before[pairs[:, 0]], pad]),
                               np.hstack([after[pairs[:, 1]], pad]))
        T = np.eye(3)
        T[:2, :2], T[:2, 2] = T3[:2, :2], T3[:2, 3]
        return T
    if pairs is not None:
        return closed_form_solve('svd', before[pairs[:, 0]], after[pairs[:, 1]])
    result = register(before, after)
    return np.asarray(result.T_target_source, dtype=np.float64)
