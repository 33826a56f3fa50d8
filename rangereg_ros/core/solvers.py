"""
Stage 6 of Rusinkiewicz-Levoy (2001): minimising the error metric.

Closed forms for point-to-point (all weighted, all return proper rotations):
``svd`` (Arun, Huang and Blostein 1987; Umeyama 1991), ``quaternion`` (Horn 1987),
``orthonormal`` (Horn, Hilden and Negahdaripour 1988) and ``dual_quaternion`` (Walker,
Shao and Volz 1991); Eggert, Lorusso and Fisher (1997) compare exactly these four.
Iterative minimisers for any metric: ``linearized`` (one small-angle linear solve per
pairing, Low 2004) and ``gauss_newton`` (a Gauss-Newton step on SE(3) via the
exponential map). In planar mode only (x, y, yaw) move.

Every solver returns the update ``T_delta`` that moves the current (already transformed)
source points onto their pairs: ``q ~ T_delta @ p``, and declares which metrics it can
minimise (``supports``), so that a metric need not know the solvers by name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import make_transform, project_planar, se3_exp, skew
from .registry import Registry
from .types import FloatArray, Points, RegistrationError, Transform

PLANAR_IDX = np.array([2, 3, 4])   # rz, tx, ty


class Solver:
    """
    A minimiser of the error metric: the stage's interface and its declared kind.

    ``closed_form``: the update is computed from the paired points alone, which is valid
    for metrics whose minimum has that closed form (``Metric.closed_form``); otherwise the
    solver iterates on the metric's Gauss-Newton system, which every metric provides.
    ``planar``: the solver can restrict the update to (x, y, yaw) for ``dof: planar``.
    """

    name: str
    closed_form = False
    planar = False

    @classmethod
    def supports(cls, metric) -> bool:
        """Return whether this solver can minimise ``metric`` (a Metric class or instance)."""
        return bool(metric.closed_form) or not cls.closed_form

    def step(self, metric, corr, w: FloatArray, planar: bool) -> Transform:
        raise NotImplementedError


SOLVERS: Registry[Solver] = Registry('solver')


def solve_normal_equations(H: FloatArray, g: FloatArray, planar: bool) -> FloatArray:
    """Solve ``H x = -g`` (6-DoF or the planar rz, tx, ty block) robustly."""
    x = np.zeros(6)
    if planar:
        Hs, gs = H[np.ix_(PLANAR_IDX, PLANAR_IDX)], g[PLANAR_IDX]
    else:
        Hs, gs = H, g
    damp = 1e-9 * max(float(np.trace(Hs)), 1e-300)
    try:
        sol = np.linalg.solve(Hs + damp * np.eye(len(gs)), -gs)
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(Hs, -gs, rcond=None)[0]
    if planar:
        x[PLANAR_IDX] = sol
    else:
        x = sol
    return x


def _centred(p: Points, q: Points, w: FloatArray):
    if p.ndim != 2 or p.shape[1] != 3 or q.shape != p.shape:
        raise ValueError(f'Expected matching (N, 3) point arrays, got {p.shape} and {q.shape}')
    sw = float(np.sum(w))
    if not sw > 0:
        raise RegistrationError('all correspondence weights are zero')
    pc, qc = (w @ p) / sw, (w @ q) / sw
    return p - pc, q - qc, pc, qc


def _pairs_in(p, q, w, planar: bool):
    """Float arrays of the paired points and weights (unit weights when None); planar: z = 0."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    w = np.ones(len(p)) if w is None else np.asarray(w, dtype=float)
    if planar:   # copy only here: the callers' arrays stay untouched
        p, q = p.copy(), q.copy()
        p[:, 2] = 0.0
        q[:, 2] = 0.0
    return p, q, w


class _ClosedForm(Solver):
    closed_form = True
    planar = True

    def rotation(self, p0: Points, q0: Points, w: FloatArray) -> FloatArray:
        raise NotImplementedError

    def solve(self, p: Points, q: Points, w=None, planar: bool = False) -> Transform:
        """Weighted least-squares rigid motion ``T`` minimising ``sum w |T p - q|^2``."""
        p, q, w = _pairs_in(p, q, w, planar)
        p0, q0, pc, qc = _centred(p, q, w)
        R = self.rotation(p0, q0, w)
        if planar:
            R = project_planar(make_transform(R, np.zeros(3)))[:3, :3]
        return make_transform(R, qc - R @ pc)

    def step(self, metric, corr, w, planar):
        return self.solve(corr.source_points, corr.target_points, w, planar)


@SOLVERS.register('svd')
@dataclass(frozen=True)
class SVDSolver(_ClosedForm):
    """SVD of the cross-covariance (Arun 1987), reflection-corrected (Umeyama 1991, Eq. 39)."""

    def rotation(self, p0, q0, w):
        S = (p0 * w[:, None]).T @ q0                 # sum w p q^T
        U, _, Vt = np.linalg.svd(S)
        d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
        return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


@SOLVERS.register('quaternion')
@dataclass(frozen=True)
class QuaternionSolver(_ClosedForm):
    """
    Unit quaternion (Horn 1987, Sec. 4).

    The rotation is the eigenvector of the largest eigenvalue of the symmetric 4x4 matrix N
    built from the cross-covariance; quaternion (w, x, y, z).
    """

    def rotation(self, p0, q0, w):
        S = (p0 * w[:, None]).T @ q0
        (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
        N = np.array([
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz]])
        _, vecs = np.linalg.eigh(N)
        q0_, qx, qy, qz = vecs[:, -1]
        return _quat_wxyz_to_matrix(q0_, qx, qy, qz)


def _quat_wxyz_to_matrix(w, x, y, z):
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [w*w + x*x - y*y - z*z, 2 * (x*y - w*z), 2 * (x*z + w*y)],
        [2 * (x*y + w*z), w*w - x*x + y*y - z*z, 2 * (y*z - w*x)],
        [2 * (x*z - w*y), 2 * (y*z + w*x), w*w - x*x - y*y + z*z]])


@SOLVERS.register('orthonormal')
@dataclass(frozen=True)
class OrthonormalSolver(_ClosedForm):
    """
    Orthonormal matrices (Horn, Hilden and Negahdaripour 1988).

    ``R = M (M^T M)^-1/2`` with ``M = sum w q p^T`` (Eq. 5), the orthonormal factor of the
    polar decomposition.

    ``(M^T M)^-1/2`` is not formed explicitly (squaring ``M`` loses half the digits on
    nearly degenerate sets); the polar factor comes from the scaled Newton iteration
    ``X <- (g X + X^-T / g) / 2`` (Higham 1986), which converges to it. When ``M`` is
    rank-deficient (coplanar points) or ``det M < 0``, the smallest eigen-direction's term
    is completed by cross products of the two dominant ones (Sec. 5), the best proper
    rotation.
    """

    def rotation(self, p0, q0, w):
        M = (q0 * w[:, None]).T @ p0
        s = np.linalg.svd(M, compute_uv=False)
        if np.linalg.det(M) > 0 and s[2] > 1e-13 * s[0]:
            X = M / s[0]
            for _ in range(60):
                Xi = np.linalg.inv(X)
                g = np.sqrt(np.linalg.norm(Xi) / np.linalg.norm(X))
                X_new = 0.5 * (g * X + Xi.T / g)
                if np.abs(X_new - X).max() < 1e-15:
                    return X_new
                X = X_new
            return X
        lam, V = np.linalg.eigh(M.T @ M)              # ascending
        lam = np.clip(lam, 0.0, None)
        if lam[1] <= 1e-24 * max(lam[2], 1e-300):
            raise RegistrationError('orthonormal: correspondences are collinear')
        v1, v2 = V[:, 2], V[:, 1]
        u1, u2 = M @ v1 / np.sqrt(lam[2]), M @ v2 / np.sqrt(lam[1])
        u3, v3 = np.cross(u1, u2), np.cross(v1, v2)
        return np.outer(u1, v1) + np.outer(u2, v2) + np.outer(u3, v3)


@SOLVERS.register('dual_quaternion')
@dataclass(frozen=True)
class DualQuaternionSolver(_ClosedForm):
    """
    Dual quaternions (Walker, Shao and Volz 1991, Sec. 3).

    Rotation and translation in one eigenproblem. Quaternions are (x, y, z, w) here, as in
    the paper; points enter as pure quaternions of half their coordinates (Eq. 30-33).
    """

    def rotation(self, p0, q0, w):
        # Not used: the dual-quaternion form solves R and t together; see solve().
        raise NotImplementedError

    def solve(self, p, q, w=None, planar=False):
        p, q, w = _pairs_in(p, q, w, planar)
        sw = float(np.sum(w))
        if not sw > 0:
            raise RegistrationError('all correspondence weights are zero')
        x, y = p / 2.0, q / 2.0
        Wx, Qy = _W(x), _Q(y)                                   # (N, 4, 4)
        C1 = -2.0 * np.einsum('n,nji,njk->ik', w, Qy, Wx)       # Eq. 34
        C3 = 2.0 * np.einsum('n,nij->ij', w, Wx - Qy)           # Eq. 36 (C2 = sw I)
        A = 0.5 * (C3.T @ C3 / (2.0 * sw) - C1 - C1.T)          # Eq. 41
        _, vecs = np.linalg.eigh(A)
        r = vecs[:, -1]
        s = -C3 @ r / (2.0 * sw)                                # Eq. 40
        R = (_W(r[None])[0].T @ _Q(r[None])[0])[:3, :3]
        t = 2.0 * (_W(r[None])[0].T @ s)[:3]
        if planar:
            T = project_planar(make_transform(R, t))
            R = T[:3, :3]
            pc, qc = (w @ p) / sw, (w @ q) / sw
            return make_transform(R, qc - R @ pc)
        return make_transform(R, t)


def _Q(v: FloatArray) -> FloatArray:
    """Left-multiplication matrices Q(r) of quaternions (x, y, z, w); 3-vectors are pure."""
    n = v.shape[0]
    if v.shape[1] == 3:
        v = np.hstack([v, np.zeros((n, 1))])
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = v[:, 3, None, None] * np.eye(3) + skew(v[:, :3])
    out[:, :3, 3] = v[:, :3]
    out[:, 3, :3] = -v[:, :3]
    out[:, 3, 3] = v[:, 3]
    return out


def _W(v: FloatArray) -> FloatArray:
    """Right-multiplication matrices W(r) of quaternions (x, y, z, w)."""
    n = v.shape[0]
    if v.shape[1] == 3:
        v = np.hstack([v, np.zeros((n, 1))])
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = v[:, 3, None, None] * np.eye(3) - skew(v[:, :3])
    out[:, :3, 3] = v[:, :3]
    out[:, 3, :3] = -v[:, :3]
    out[:, 3, 3] = v[:, 3]
    return out


@SOLVERS.register('linearized')
@dataclass(frozen=True)
class LinearizedSolver(Solver):
    """
    Linearized rotation (Low 2004): one linear least-squares solve per pairing.

    The solve uses ``R ~ I + [omega]x`` and is projected back onto SO(3); the symmetric metric
    uses its own linearisation.
    """

    closed_form = False
    planar = True

    def step(self, metric, corr, w, planar):
        if hasattr(metric, 'linearized_step'):
            T = metric.linearized_step(corr, w, planar)
            return project_planar(T) if planar else T
        H, g, _, _ = metric.system(corr, w)
        x = solve_normal_equations(H, g, planar)
        U, _, Vt = np.linalg.svd(np.eye(3) + skew(x[:3]))
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        return make_transform(R, x[3:])


@SOLVERS.register('gauss_newton')
@dataclass(frozen=True)
class GaussNewtonSolver(Solver):
    """A Gauss-Newton step on SE(3): ``T_delta = exp(dxi)``, ``H dxi = -g``."""

    closed_form = False
    planar = True

    def step(self, metric, corr, w, planar):
        H, g, _, _ = metric.system(corr, w)
        return se3_exp(solve_normal_equations(H, g, planar))


def closed_form_solve(name: str, p: Points, q: Points, w=None, planar=False) -> Transform:
    """Compute ``T`` with ``q ~ T p`` by closed-form solver ``name`` (a convenience)."""
    solver = SOLVERS.create(name)
    if not solver.closed_form:
        raise ValueError(f'{name} is not a closed-form solver')
    return solver.solve(p, q, w, planar)
