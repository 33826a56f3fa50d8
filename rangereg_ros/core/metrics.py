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

import numba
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
        H, g, cost = _plane_system(np.ascontiguousarray(corr.source_points, dtype=np.float64),
                                   np.ascontiguousarray(corr.target_points, dtype=np.float64),
                                   np.ascontiguousarray(corr.target_normals, dtype=np.float64),
                                   np.ascontiguousarray(w, dtype=np.float64))
        return H, g, cost, len(corr)


@numba.njit(cache=True)
def _plane_system(p, q, n, w):
    """
    Point-to-plane normal equations in one pass (Low 2004, Eq. 8 with weights).

    ``e = n.(p - q)`` and ``J = [p x n, n]`` (left perturbation, rotation first);
    returns ``H = sum w J^T J``, ``g = sum w J^T e`` and ``sum w e^2``.
    """
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    cost = 0.0
    for k in range(p.shape[0]):
        x, y, z = p[k, 0], p[k, 1], p[k, 2]
        a, b, c = n[k, 0], n[k, 1], n[k, 2]
        e = a * (x - q[k, 0]) + b * (y - q[k, 1]) + c * (z - q[k, 2])
        J[0], J[1], J[2] = y * c - z * b, z * a - x * c, x * b - y * a
        J[3], J[4], J[5] = a, b, c
        wk = w[k]
        for i in range(6):
            wi = wk * J[i]
            g[i] += wi * e
            for j in range(i, 6):
                H[i, j] += wi * J[j]
        cost += wk * e * e
    for i in range(6):
        for j in range(i):
            H[i, j] = H[j, i]
    return H, g, cost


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
        return _gicp_system(np.ascontiguousarray(corr.source_points),
                            np.ascontiguousarray(corr.target_points),
                            np.ascontiguousarray(corr.source_cov),
                            np.ascontiguousarray(corr.target_cov),
                            np.ascontiguousarray(w, dtype=np.float64)) + (3 * len(corr),)


@numba.njit(cache=True)
def _gicp_system(p, q, Cs, Ct, w):
    """
    GICP normal equations ``H = sum J^T M J``, ``g = sum J^T M e`` (Segal et al. 2009, Eq. 2).

    ``e = q - p``, ``M = w (C_q + C_p)^-1`` with the source covariance already rotated,
    ``J = [[p]x, -I]`` for the left perturbation (rotation first); returns (H, g, cost).
    """
    H = np.zeros((6, 6))
    g = np.zeros(6)
    cost = 0.0
    C = np.empty((3, 3))
    M = np.empty((3, 3))
    P = np.empty((3, 3))
    A = np.empty((3, 3))
    for n in range(p.shape[0]):
        for i in range(3):
            for j in range(3):
                C[i, j] = Ct[n, i, j] + Cs[n, i, j]
        a, b, c = C[0, 0], C[0, 1], C[0, 2]
        d, e_, f = C[1, 1], C[1, 2], C[2, 2]
        c00, c01, c02 = d * f - e_ * e_, c * e_ - b * f, b * e_ - c * d
        c11, c12, c22 = a * f - c * c, b * c - a * e_, a * d - b * b
        det = a * c00 + b * c01 + c * c02
        if abs(det) > 1e-300:
            s = w[n] / det
            M[0, 0], M[0, 1], M[0, 2] = c00 * s, c01 * s, c02 * s
            M[1, 0], M[1, 1], M[1, 2] = c01 * s, c11 * s, c12 * s
            M[2, 0], M[2, 1], M[2, 2] = c02 * s, c12 * s, c22 * s
        else:
            M[:, :] = np.linalg.inv(C) * w[n]
        x, y, z = p[n, 0], p[n, 1], p[n, 2]
        P[0, 0], P[0, 1], P[0, 2] = 0.0, -z, y
        P[1, 0], P[1, 1], P[1, 2] = z, 0.0, -x
        P[2, 0], P[2, 1], P[2, 2] = -y, x, 0.0
        e0, e1, e2 = q[n, 0] - x, q[n, 1] - y, q[n, 2] - z
        for i in range(3):
            for j in range(3):
                A[i, j] = M[i, 0] * P[0, j] + M[i, 1] * P[1, j] + M[i, 2] * P[2, j]
        for i in range(3):
            for j in range(3):
                H[i, j] += P[0, i] * A[0, j] + P[1, i] * A[1, j] + P[2, i] * A[2, j]
                H[i, 3 + j] -= P[0, i] * M[0, j] + P[1, i] * M[1, j] + P[2, i] * M[2, j]
                H[3 + i, 3 + j] += M[i, j]
        m0 = M[0, 0] * e0 + M[0, 1] * e1 + M[0, 2] * e2
        m1 = M[1, 0] * e0 + M[1, 1] * e1 + M[1, 2] * e2
        m2 = M[2, 0] * e0 + M[2, 1] * e1 + M[2, 2] * e2
        g[0] += m1 * z - m2 * y                  # (M e) x p
        g[1] += m2 * x - m0 * z
        g[2] += m0 * y - m1 * x
        g[3] -= m0
        g[4] -= m1
        g[5] -= m2
        cost += e0 * m0 + e1 * m1 + e2 * m2
    for i in range(3):
        for j in range(3):
            H[3 + j, i] = H[i, 3 + j]
    return H, g, cost
