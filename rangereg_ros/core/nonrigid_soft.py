"""
Coarse soft-assignment stage of the nonrigid motion field, and surface/curve frames.

The fine levels of :mod:`.nonrigid` match closest points: a large bend or stretch puts
them in a local minimum (a squeezed or folded field) before they ever see the right
correspondence. The coarse stage therefore estimates a wide Gaussian-RBF field with soft
assignments over all pairs of (subsets of) the two point sets, an EM algorithm whose
variance starts at the size of the data and shrinks as the fit improves, so that the
matching is global at first and local at the end:

* the Gaussian-mixture view of point matching with an annealed variance: EM-ICP
  (Granger & Pennec, ECCV 2002, sec. 3) and the deterministic annealing of TPS-RPM (Chui &
  Rangarajan, CVIU 89, 2003, sec. 4), which shows why the soft correspondence must come
  before the fine nonrigid fit;
* the E-step, the uniform outlier term and the variance update of coherent point drift
  (Myronenko & Song, PAMI 32(12), 2010, eqs. (7), (20) and Fig. 4), and its motion-
  coherence regulariser ``lambda/2 tr(W^T G W)`` (eq. (21)), here on a farthest-point
  subset of centres (a low-rank field, as the fine levels use) rather than on every point:
  the M-step solves ``(B^T d(P1) B + lambda sigma^2 G_cc) W = B^T (P Y - d(P1) X)``
  with ``B`` the (points x centres) Gaussian basis.

The code is our own; only the formulation follows the papers.

Curves (N x 2 point sets) use the same field in 2-D; their local frame is the tangent
``t`` and normal ``n`` of a parabola fitted to the k nearest points in the PCA frame of the
neighbourhood (do Carmo 1976, sec. 1-5: curvature ``kappa = h'' / (1 + h'^2)^(3/2)``), the
curve analogue of the principal frame of a surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
from scipy import linalg
from scipy.spatial import cKDTree

from .surface import principal_frames
from .types import FloatArray


@dataclass
class Frames:
    """
    Local frames of a surface (D = 3) or a curve (D = 2) at some of its points.

    ``tangents`` holds the principal directions ``(r1, r2)`` of a surface or the tangent
    ``(t,)`` of a curve; ``k1``/``k2`` the principal curvatures (a curve: its curvature and
    0); ``gauss`` the intrinsic curvature used for the homothetic dilation (a surface: K =
    k1 k2, which scales as 1/area; a curve: kappa, which scales as 1/length).
    """

    normals: FloatArray
    tangents: Tuple[FloatArray, ...]
    k1: FloatArray
    k2: FloatArray

    @property
    def gauss(self) -> FloatArray:
        return self.k1 * self.k2 if len(self.tangents) == 2 else self.k1


def local_frames(points: FloatArray, k: int, query: Optional[Sequence[int]] = None,
                 tree: Optional[cKDTree] = None, curve_k: int = 7) -> Frames:
    """Principal frames of a surface (N x 3) or tangent/normal frames of a curve (N x 2)."""
    if points.shape[1] == 3:
        fr = principal_frames(points, k, query=query, tree=tree)
        return Frames(fr.normals, (fr.r1, fr.r2), fr.k1, fr.k2)
    return curve_frames(points, min(k, curve_k), query=query, tree=tree)


def curve_frames(points: FloatArray, k: int = 7, query: Optional[Sequence[int]] = None,
                 tree: Optional[cKDTree] = None) -> Frames:
    """
    Tangent, normal and curvature of a sampled 2-D curve from k-NN parabola fits.

    In the PCA frame ``(e, m)`` of the neighbourhood the curve is ``h(u) = a u^2 + b u + c``;
    at the point the tangent is ``e + h' m``, the normal ``m - h' e`` (normalised, oriented
    away from the centroid) and the curvature ``kappa = -2a / (1 + b^2)^(3/2)`` (positive
    where the curve bends away from its normal, as for surfaces in :mod:`.surface`).
    """
    pts = np.asarray(points, dtype=np.float64)
    tree = tree if tree is not None else cKDTree(pts)
    idx = np.arange(pts.shape[0]) if query is None else np.asarray(query, dtype=np.intp)
    k = max(3, min(int(k), pts.shape[0]))
    p0 = pts[idx]
    _, nn = tree.query(p0, k=k)
    nb = pts[nn] - p0[:, None, :]
    cen = nb - nb.mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum('nki,nkj->nij', cen, cen))
    m0, e0 = vec[:, :, 0], vec[:, :, 1]
    flip = np.einsum('ni,ni->n', m0, p0 - pts.mean(axis=0)) < 0
    m0[flip] *= -1
    u = np.einsum('nki,ni->nk', nb, e0)
    h = np.einsum('nki,ni->nk', nb, m0)
    s = np.sqrt(np.mean(u * u, axis=1)) + 1e-300
    us = u / s[:, None]
    A = np.stack([us * us, us, np.ones_like(us)], axis=2)
    AtA = np.einsum('nki,nkj->nij', A, A) + 1e-12 * np.eye(3)
    coef = np.linalg.solve(AtA, np.einsum('nki,nk->ni', A, h)[:, :, None])[:, :, 0]
    a, b = coef[:, 0] / s ** 2, coef[:, 1] / s
    W = np.sqrt(1.0 + b * b)
    t = (e0 + b[:, None] * m0) / W[:, None]
    n = (m0 - b[:, None] * e0) / W[:, None]
    kappa = -2.0 * a / W ** 3
    return Frames(n, (t,), kappa, np.zeros_like(kappa))


def moved_normals(tangents_moved: Sequence[FloatArray]) -> Tuple[FloatArray, FloatArray]:
    """
    Return the normal and modulus of dilation of moved tangents ``X'_i = r_i + J r_i``.

    A surface: ``n' ~ X'_1 x X'_2`` and ``delta = |X'_1 x X'_2|`` (area ratio); a curve:
    ``n' ~ rot90(X'_1)`` and ``delta = |X'_1|`` (length ratio).
    """
    if len(tangents_moved) == 2:
        c = np.cross(tangents_moved[0], tangents_moved[1])
    else:
        x = tangents_moved[0]
        c = np.c_[-x[:, 1], x[:, 0]]
    d = np.linalg.norm(c, axis=1)
    return c / np.maximum(d, 1e-12)[:, None], d


def dilation_gradients(tangents_moved: Sequence[FloatArray]
                       ) -> Tuple[FloatArray, Tuple[FloatArray, ...]]:
    """
    Return the modulus of dilation and its gradient with respect to each moved tangent.

    ``d|X1 x X2| = (X2 x u) . dX1 + (u x X1) . dX2`` with ``u`` the unit normal, and for a
    curve ``d|X1| = (X1 / |X1|) . dX1``.
    """
    if len(tangents_moved) == 2:
        X1, X2 = tangents_moved
        u, d = moved_normals(tangents_moved)
        return d, (np.cross(X2, u), np.cross(u, X1))
    X1 = tangents_moved[0]
    d = np.linalg.norm(X1, axis=1)
    return d, (X1 / np.maximum(d, 1e-12)[:, None],)


def gaussian_basis(x: FloatArray, c: FloatArray, s: float) -> FloatArray:
    """``exp(-|x - c|^2 / (2 s^2))`` for every pair of rows (chunk-free: small sets)."""
    d2 = (np.sum(x * x, axis=1)[:, None] + np.sum(c * c, axis=1)[None, :] - 2.0 * x @ c.T)
    return np.exp(-np.maximum(d2, 0.0) * (0.5 / s ** 2))


def soft_assignment_field(x: FloatArray, y: FloatArray, centres: FloatArray, beta: float,
                          lam: float, outlier: float = 0.05, iterations: int = 60,
                          tolerance: float = 1e-5, keep_sigma: float = 0.0
                          ) -> Tuple[FloatArray, float, int, FloatArray, float]:
    """
    Fit a Gaussian-RBF field moving points ``x`` onto ``y`` by EM with soft assignments.

    The field is ``v(p) = sum_j w_j exp(-|p - c_j|^2 / (2 beta^2))`` over ``centres``.
    E-step (Myronenko & Song 2010, eq. (7)): ``P_mn ~ exp(-|y_n - T_m|^2 / (2 s^2))``
    normalised over m with a uniform outlier term of weight ``outlier``; M-step: the
    regularised weighted least squares of the module docstring; variance update: the
    weighted mean squared distance (eq. (20) / EM-ICP), which anneals the assignment from
    global to local. Returns ``(W, s^2, iterations done, W_kept, s^2_kept)``: the last
    two are the field and variance of the first iteration whose ``s`` fell to
    ``keep_sigma`` (the final ones when it never did, or with ``keep_sigma=0``). Below
    about the sample spacing the soft assignment of two independent samplings fits their
    sampling noise, and its mixture shrinks the field along the surface; the caller keeps
    the final field only where the sets turn out to be the same samples, moved (then ``s``
    goes on falling by about a quarter an iteration; past the kept field the iterations
    stop once it falls by less than 10 % an iteration).
    """
    m, dim = x.shape
    n = y.shape[0]
    B = gaussian_basis(x, centres, beta)
    Gcc = gaussian_basis(centres, centres, beta)
    W = np.zeros((centres.shape[0], dim))
    T = x.copy()
    # initial variance: the mean squared distance over all pairs (CPD), in closed form
    s2 = float(n * np.sum(x * x) + m * np.sum(y * y)
               - 2.0 * np.dot(x.sum(axis=0), y.sum(axis=0))) / (dim * m * n)
    yy = np.sum(y * y, axis=1)
    done = 0
    q_prev = np.inf
    kept: Optional[Tuple[FloatArray, float]] = None
    for done in range(1, iterations + 1):
        # P = exp(-|T_m - y_n|^2 / (2 s^2)), built in one (M, N) buffer
        P = T @ y.T
        P *= 2.0
        P -= np.sum(T * T, axis=1)[:, None]
        P -= yy[None, :]
        np.minimum(P, 0.0, out=P)
        P *= 0.5 / s2
        np.exp(P, out=P)
        c = (2.0 * np.pi * s2) ** (dim / 2.0) * outlier / max(1.0 - outlier, 1e-12) * m / n
        P /= P.sum(axis=0, keepdims=True) + c
        P1 = P.sum(axis=1)
        Np = float(P1.sum())
        if Np < 1e-9:
            break
        PY = P @ y
        BtP = B.T * P1[None, :]
        H = BtP @ B + lam * s2 * Gcc
        H[np.diag_indices_from(H)] += 1e-10 * (1.0 + np.abs(np.diag(H)).max())
        rhs = B.T @ (PY - P1[:, None] * x)
        try:
            W = linalg.solve(H, rhs, assume_a='pos')
        except (linalg.LinAlgError, ValueError):
            W = linalg.lstsq(H, rhs)[0]
        T = x + B @ W
        Pt1 = P.sum(axis=0)
        q = (float(Pt1 @ yy) - 2.0 * float(np.sum(PY * T))
             + float(P1 @ np.sum(T * T, axis=1))) / (Np * dim)
        s2_prev, s2 = s2, max(q, 1e-10)
        if kept is not None and s2 > 0.81 * s2_prev:
            break          # past the kept field, s falls by < 10 % an iteration: a plateau
        if kept is None and keep_sigma > 0 and s2 <= keep_sigma ** 2:
            kept = (W, s2)
        if abs(q_prev - q) < tolerance * max(q, 1e-12) or s2 <= 1e-10:
            break
        q_prev = q
    if kept is None:
        kept = (W, s2)
    return W, s2, done, kept[0], kept[1]
