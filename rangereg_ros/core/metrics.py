"""
Stage 5 of Rusinkiewicz-Levoy (2001): the error metric.

A metric gives per-pair scalar residuals (metres, used by weighting, rejection and the
RMSE) and the Gauss-Newton system ``H dxi = -g`` for a left perturbation
``T <- exp(dxi) T`` with ``dxi = (omega, v)`` (rotation first), evaluated at the current
pairs (source points already moved by the current estimate). Which minimisers apply is
asked of the solvers (``Solver.supports``), not listed here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import FrozenSet, Tuple

import numpy as np

from .geometry import make_transform, skew, so3_exp
from .registry import Registry
from .solvers import SOLVERS, solve_normal_equations
from .types import Correspondences, FloatArray


class _SupportedSolvers:
    """``Metric.solvers``: the names of the registered solvers that support the metric."""

    def __get__(self, obj, owner) -> FrozenSet[str]:
        return frozenset(n for n in SOLVERS.names() if SOLVERS.get(n).supports(owner))


class Metric:
    """
    An error metric: the stage's interface and the defaults of its capabilities.

    ``needs_source_normals``, ``needs_target_normals`` and ``needs_covariances`` ask the loop
    to attach those to the pairs; ``min_pairs`` is the fewest pairs that constrain the pose;
    ``closed_form``: the minimum has a closed form in the paired points alone (Horn 1987),
    so the closed-form solvers apply. ``solvers`` lists the registered solvers that support
    the metric.
    """

    name: str
    needs_source_normals = False
    needs_target_normals = False
    needs_covariances = False
    closed_form = False
    min_pairs = 6
    solvers = _SupportedSolvers()

    def residuals(self, corr: Correspondences) -> FloatArray:
        raise NotImplementedError

    def system(self, corr: Correspondences, w: FloatArray
               ) -> Tuple[FloatArray, FloatArray, float, int]:
        """Return ``(H, g, weighted cost, number of scalar residuals)``."""
        raise NotImplementedError


METRICS: Registry[Metric] = Registry('metric')


def _weighted_normal_equations(J: FloatArray, e: FloatArray, w: FloatArray):
    """H = sum w J^T J, g = sum w J^T e for scalar residuals (J: (K, 6), e: (K,))."""
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ e, float(np.sum(w * e * e))


@METRICS.register('point_to_point')
@dataclass(frozen=True)
class PointToPointMetric(Metric):
    """``sum w |R p + t - q|^2`` (Besl and McKay 1992, Eq. 5 of Sec. III)."""

    closed_form = True
    needs_source_normals = False
    needs_target_normals = False
    needs_covariances = False
    min_pairs = 3

    def residuals(self, corr):
        return corr.distances

    def system(self, corr, w):
        p, e = corr.source_points, corr.source_points - corr.target_points
        # J_i = [-[p]x, I] (3x6); H = sum w J^T J in closed form per block.
        P = skew(p)
        H = np.zeros((6, 6))
        H[:3, :3] = -np.einsum('n,nij,njk->ik', w, P, P)    # sum w P^T P, P^T = -P
        H[:3, 3:] = np.einsum('n,nij->ij', w, P)
        H[3:, :3] = H[:3, 3:].T
        H[3:, 3:] = float(w.sum()) * np.eye(3)
        g = np.concatenate([np.einsum('n,nij,nj->i', w, P, e), (w[:, None] * e).sum(0)])
        return H, g, float(np.sum(w * np.einsum('ij,ij->i', e, e))), 3 * len(corr)


@METRICS.register('point_to_plane')
@dataclass(frozen=True)
class PointToPlaneMetric(Metric):
    """``sum w (n_q . (R p + t - q))^2`` (Chen and Medioni 1992; linearised by Low 2004)."""

    needs_source_normals = False
    needs_target_normals = True
    needs_covariances = False
    min_pairs = 6

    def residuals(self, corr):
        return np.abs(np.einsum('ij,ij->i', corr.source_points - corr.target_points,
                                corr.target_normals))

    def system(self, corr, w):
        p, n = corr.source_points, corr.target_normals
        e = np.einsum('ij,ij->i', p - corr.target_points, n)
        J = np.hstack([np.cross(p, n), n])
        H, g, cost = _weighted_normal_equations(J, e, w)
        return H, g, cost, len(corr)


@METRICS.register('symmetric')
@dataclass(frozen=True)
class SymmetricMetric(Metric):
    """
    Symmetric objective ``sum w ((R p + t - q) . (R n_p + n_q))^2`` (Rusinkiewicz 2019).

    ``linearized`` uses the paper's rotate-both-halves linearisation (Sec. 3.2, Eq. 9) and
    composition; ``gauss_newton`` differentiates the residual exactly.
    """

    needs_source_normals = True
    needs_target_normals = True
    needs_covariances = False
    min_pairs = 6

    def residuals(self, corr):
        n = _oriented_sum(corr.source_normals, corr.target_normals)
        nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return np.abs(np.einsum('ij,ij->i', corr.source_points - corr.target_points, nn))

    def system(self, corr, w):
        p, q = corr.source_points, corr.target_points
        n = _oriented_sum(corr.source_normals, corr.target_normals)
        npn = np.where(np.einsum('ij,ij->i', corr.source_normals, corr.target_normals)[:, None]
                       < 0, -corr.source_normals, corr.source_normals)
        e = np.einsum('ij,ij->i', p - q, n)
        J = np.hstack([np.cross(p, n) + np.cross(npn, p - q), n])
        H, g, cost = _weighted_normal_equations(J, e, w)
        return H, g, cost, len(corr)

    def linearized_step(self, corr, w, planar: bool):
        """One solve of Eq. 9 in centred coordinates, composed as in the paper's Sec. 3.3."""
        p, q = corr.source_points, corr.target_points
        sw = max(float(w.sum()), 1e-300)
        pc, qc = (w @ p) / sw, (w @ q) / sw
        p0, q0 = p - pc, q - qc
        n = _oriented_sum(corr.source_normals, corr.target_normals)
        e = np.einsum('ij,ij->i', p0 - q0, n)
        J = np.hstack([np.cross(p0 + q0, n), n])
        H, g, _ = _weighted_normal_equations(J, e, w)
        x = solve_normal_equations(H, g, planar)
        a_tilde, t_tilde = x[:3], x[3:]
        tan_theta = float(np.linalg.norm(a_tilde))
        theta = np.arctan(tan_theta)
        axis = a_tilde / tan_theta if tan_theta > 0 else np.zeros(3)
        R = so3_exp(axis * theta)
        t = t_tilde * np.cos(theta)
        # T = Tr(q_c) R Tr(t) R Tr(-p_c)
        return (make_transform(np.eye(3), qc) @ make_transform(R, np.zeros(3))
                @ make_transform(np.eye(3), t) @ make_transform(R, np.zeros(3))
                @ make_transform(np.eye(3), -pc))


def _oriented_sum(ns, nt):
    """``n_p + n_q`` with the source normal flipped to agree with the target's."""
    s = np.where(np.einsum('ij,ij->i', ns, nt)[:, None] < 0, -ns, ns)
    return s + nt


@METRICS.register('plane_to_plane')
@dataclass(frozen=True)
class PlaneToPlaneMetric(Metric):
    """
    Generalized ICP (Segal, Haehnel and Thrun 2009).

    Minimizes ``sum e^T (C_q + R C_p R^T)^-1 e``, ``e = q - (R p + t)`` (Eq. 2); the
    covariances are plane-like (Sec. III.B).
    """

    needs_source_normals = False
    needs_target_normals = False
    needs_covariances = True
    min_pairs = 6

    def residuals(self, corr):
        return corr.distances

    def system(self, corr, w):
        p = corr.source_points
        e = corr.target_points - p
        M = inv3_symmetric(corr.target_cov + corr.source_cov)       # (K, 3, 3)
        Mw = M * w[:, None, None]
        # J_i = [[p]x, -I]; H = sum J^T M J, g = sum J^T M e; [p]x^T v = v x p.
        P = skew(p)
        Pt = P.transpose(0, 2, 1)
        H = np.zeros((6, 6))
        H[:3, :3] = np.matmul(Pt, np.matmul(Mw, P)).sum(axis=0)
        H[:3, 3:] = -np.matmul(Pt, Mw).sum(axis=0)
        H[3:, :3] = H[:3, 3:].T
        H[3:, 3:] = Mw.sum(axis=0)
        Me = np.matmul(Mw, e[:, :, None])[:, :, 0]
        g = np.concatenate([np.cross(Me, p).sum(axis=0), -Me.sum(axis=0)])
        cost = float(np.einsum('ni,ni->', e, Me))
        return H, g, cost, 3 * len(corr)


def inv3_symmetric(A: FloatArray) -> FloatArray:
    """Inverse of symmetric positive-definite 3x3 matrices via the adjugate (vectorised)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    if not np.all(np.abs(det) > 1e-300):
        return np.linalg.inv(A)
    out = np.empty_like(A)
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = c00, c01, c02
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = c01, c11, c12
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = c02, c12, c22
    return out / det[:, None, None]
