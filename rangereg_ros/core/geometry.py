"""SE(3) helpers and local surface features (normals, curvature, covariances)."""

from __future__ import annotations

from typing import Optional, Tuple

import numba
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .types import FloatArray, Normals, Points, Transform
from .voxel_hash import neighbourhood_covariances


PARALLEL_QUERY_MIN = 8000


def query_workers(n_queries: int, k: int = 1) -> int:
    """
    Choose the number of threads for a k-d tree query.

    One below ``PARALLEL_QUERY_MIN`` point-neighbour lookups, where starting and joining the
    worker threads costs more than the query they would share, else all.
    """
    return -1 if n_queries * k >= PARALLEL_QUERY_MIN else 1


def transform_points(T: Transform, points: Points) -> Points:
    """Apply ``p' = R p + t`` to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(T: Transform, vectors: Points) -> Points:
    return vectors @ T[:3, :3].T


def make_transform(R: FloatArray, t: FloatArray) -> Transform:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: Transform) -> Transform:
    """Inverse of a rigid transform, or of a stack of them (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum('...ij,...j->...i', Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def orthonormalize(T: Transform, tol: float = 1e-2, name: str = 'T') -> Transform:
    """
    Return ``T`` with its rotation replaced by the nearest rotation matrix (SVD).

    Products of rigid transforms drift from SO(3) by rounding; left alone, ``invert``
    (which uses ``R^T``) doubles the drift at every composition and a tracker's pose
    degenerates within tens of scans. Raises ValueError when ``T`` is not close to a
    rigid transform at all (``max |R^T R - I| > tol``).
    """
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or T.shape != (4, 4) or np.any(T[3] != (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f'`{name}` is not a rigid transform (max |R^T R - I| = {err:.3g}, '
                         f'last row {T[3].tolist()})')
    if err == 0.0:
        return T
    U, _, Vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return out


def pose_from_xyzrpy(values) -> Transform:
    """4x4 pose from x y z [m] roll pitch yaw [rad] (REP 103: extrinsic x-y-z, R = Rz Ry Rx)."""
    x, y, z, roll, pitch, yaw = (float(v) for v in values)
    return make_transform(Rotation.from_euler('xyz', [roll, pitch, yaw]).as_matrix(),
                          np.array([x, y, z]))


def quat_to_matrix(q) -> FloatArray:
    """(K, 4) quaternions (x, y, z, w; the TUM and geometry_msgs order) -> (K, 3, 3)."""
    return Rotation.from_quat(np.asarray(q, dtype=float).reshape(-1, 4)).as_matrix()


def matrix_to_quat(R) -> FloatArray:
    """(K, 3, 3) rotation matrices -> (K, 4) quaternions (x, y, z, w) with w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=float).reshape(-1, 3, 3)).as_quat()
    q[q[:, 3] < 0] *= -1
    return q


def skew(v: FloatArray) -> FloatArray:
    """Build cross-product matrices: (..., 3) -> (..., 3, 3), ``[a]x @ b == a x b``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def so3_exp(w: FloatArray) -> FloatArray:
    """Rodrigues' formula: rotation vector (3,) -> rotation matrix."""
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * (K @ K)


def so3_log(R: FloatArray) -> FloatArray:
    """Rotation matrix -> rotation vector (3,)."""
    return Rotation.from_matrix(R).as_rotvec()


def se3_exp(xi: FloatArray) -> Transform:
    """Exponential map of a twist ``xi = (omega, v)`` (rotation first)."""
    w, v = xi[:3], xi[3:]
    return make_transform(so3_exp(w), _se3_V(w) @ v)


def _se3_V(w: FloatArray) -> FloatArray:
    """Compute the matrix V of the SE(3) exponential, ``t = V v`` (Rodrigues' series)."""
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-12:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * (K @ K))


def se3_log(T: Transform) -> FloatArray:
    """Return the twist ``(omega, v)`` (rotation first) of ``T``; ``se3_exp`` inverts it."""
    w = so3_log(T[:3, :3])
    return np.concatenate([w, np.linalg.solve(_se3_V(w), T[:3, 3])])


def rotation_angle(R: FloatArray) -> float:
    """Angle of a rotation matrix in radians."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def transform_error(T: Transform, T_ref: Transform) -> Tuple[float, float]:
    """Return (translation error [m], rotation error [rad]) of ``T`` against ``T_ref``."""
    E = invert(T_ref) @ T
    return float(np.linalg.norm(E[:3, 3])), rotation_angle(E[:3, :3])


def project_planar(T: Transform) -> Transform:
    """Nearest planar motion (x, y, yaw) to ``T``."""
    yaw = np.arctan2(T[1, 0], T[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = T[:2, 3]
    return out


class LocalFeatures:
    """
    Normals, curvature and covariances from the k nearest neighbours (PCA).

    Curvature is the surface variation ``lambda_0 / (lambda_0 + lambda_1 + lambda_2)``
    (Pauly, Gross, Kobbelt 2002); normals point towards ``viewpoint``. ``eigenvectors``
    (columns ascending) are computed on first use.
    """

    def __init__(self, normals: Normals, curvature: FloatArray, covariances: FloatArray,
                 eigenvalues: FloatArray, eigenvectors: Optional[FloatArray] = None) -> None:
        self.normals = normals
        self.curvature = curvature
        self.covariances = covariances
        self.eigenvalues = eigenvalues      # (N, 3) ascending
        self._eigenvectors = eigenvectors

    @property
    def eigenvectors(self) -> FloatArray:
        if self._eigenvectors is None:
            _, vecs = np.linalg.eigh(self.covariances)
            flip = np.einsum('ij,ij->i', vecs[:, :, 0], self.normals) < 0
            vecs[flip, :, 0] *= -1
            self._eigenvectors = vecs
        return self._eigenvectors

    def take(self, rows) -> 'LocalFeatures':
        """Return the features of a subset of the points."""
        ev = None if self._eigenvectors is None else self._eigenvectors[rows]
        return LocalFeatures(self.normals[rows], self.curvature[rows],
                             self.covariances[rows], self.eigenvalues[rows], ev)


@numba.njit(cache=True, parallel=True)
def _eig3_closed_form(A):
    """Per-row eigenvalues, smallest eigenvector and fallback flag (see symmetric_eig3)."""
    n = A.shape[0]
    evals = np.empty((n, 3))
    vec = np.empty((n, 3))
    bad = np.zeros(n, dtype=np.bool_)
    for r in numba.prange(n):
        a00, a11, a22 = A[r, 0, 0], A[r, 1, 1], A[r, 2, 2]
        a01, a02, a12 = A[r, 0, 1], A[r, 0, 2], A[r, 1, 2]
        q = (a00 + a11 + a22) / 3.0
        p1 = a01 * a01 + a02 * a02 + a12 * a12
        p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
        p = np.sqrt(p2 / 6.0)
        s = p if p > 0 else 1.0
        b00, b11, b22 = (a00 - q) / s, (a11 - q) / s, (a22 - q) / s
        b01, b02, b12 = a01 / s, a02 / s, a12 / s
        det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
               + b02 * (b01 * b12 - b11 * b02))
        phi = np.arccos(min(max(det / 2.0, -1.0), 1.0)) / 3.0
        l_max = q + 2.0 * p * np.cos(phi)
        l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
        evals[r, 0], evals[r, 1], evals[r, 2] = l_min, 3.0 * q - l_max - l_min, l_max
        # rows of A - l_min I; the eigenvector is the longest cross product of two of them
        m00, m11, m22 = a00 - l_min, a11 - l_min, a22 - l_min
        best = -1.0
        vx = vy = vz = 0.0
        for pair in range(3):
            if pair == 0:      # rows 0 x 1
                ux, uy, uz, wx, wy, wz = m00, a01, a02, a01, m11, a12
            elif pair == 1:    # rows 0 x 2
                ux, uy, uz, wx, wy, wz = m00, a01, a02, a02, a12, m22
            else:              # rows 1 x 2
                ux, uy, uz, wx, wy, wz = a01, m11, a12, a02, a12, m22
            cx, cy, cz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            c2 = cx * cx + cy * cy + cz * cz
            if c2 > best:
                best, vx, vy, vz = c2, cx, cy, cz
        nrm = np.sqrt(best)
        scale = max(abs(l_max), 1e-300)
        bad[r] = not (nrm > 1e-10 * scale * scale) or \
            not (evals[r, 1] - evals[r, 0] > 1e-8 * scale)
        if nrm > 0:
            vx, vy, vz = vx / nrm, vy / nrm, vz / nrm
        vec[r, 0], vec[r, 1], vec[r, 2] = vx, vy, vz
    return evals, vec, bad


def symmetric_eig3(A: FloatArray) -> Tuple[FloatArray, FloatArray]:
    """
    Eigenvalues (ascending) and the smallest eigenvector of symmetric 3x3 matrices.

    Closed-form eigenvalues from the characteristic cubic (Smith 1961), the eigenvector
    as the largest cross product of two rows of ``A - lambda_0 I`` (a compiled kernel);
    matrices whose smallest eigenvalue is (nearly) repeated fall back to LAPACK.
    """
    A = np.ascontiguousarray(A, dtype=np.float64).reshape(-1, 3, 3)
    evals, vec, bad = _eig3_closed_form(A)
    if bad.any():
        w, v = np.linalg.eigh(A[bad])
        evals[bad] = w
        vec[bad] = v[:, :, 0]
    return evals, vec


def estimate_features(points: Points, k: int = 15, tree: Optional[cKDTree] = None,
                      viewpoint: Optional[FloatArray] = None, workers: int = 0,
                      neighbours: Optional[np.ndarray] = None) -> LocalFeatures:
    """
    PCA of each point's k-neighbourhood (k is clipped to the cloud size).

    ``neighbours`` (N, k) rows of each point's k nearest points, when another index has
    found them already (no k-d tree is built or queried then).
    """
    n = points.shape[0]
    if n < 3:
        z = np.zeros((n, 3))
        z[:, 2] = 1.0
        return LocalFeatures(z, np.zeros(n), np.tile(np.eye(3) * 1e-6, (n, 1, 1)),
                             np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)))
    k = int(min(k, n))
    if neighbours is not None:
        idx = neighbours[:, :k]
    else:
        if tree is None:
            tree = cKDTree(points)
        _, idx = tree.query(points, k=k, workers=workers or query_workers(n, k))
    if np.ptp(points[:, 2]) == 0.0:
        return _planar_features(points, idx, viewpoint)
    cov, _ = neighbourhood_covariances(np.ascontiguousarray(points, dtype=np.float64),
                                       np.ascontiguousarray(idx.reshape(n, k), dtype=np.int64))
    evals, normals = symmetric_eig3(cov)
    evals = np.clip(evals, 0.0, None)
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=float)
    flip = np.einsum('ij,ij->i', normals, vp - points) < 0
    normals[flip] *= -1
    total = evals.sum(axis=1)
    curvature = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 0.0)
    return LocalFeatures(normals, curvature, cov, evals)


def _planar_features(points: Points, idx, viewpoint) -> LocalFeatures:
    """Features of 2-D scans (all z equal): normals stay in the xy plane."""
    nb = points[idx][:, :, :2]
    d = nb - nb.mean(axis=1, keepdims=True)
    cov2 = np.matmul(d.transpose(0, 2, 1), d) / idx.shape[1]
    evals2, evecs2 = np.linalg.eigh(cov2)
    n = points.shape[0]
    normals = np.zeros((n, 3))
    normals[:, :2] = evecs2[:, :, 0]
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=float)
    flip = np.einsum('ij,ij->i', normals, vp - points) < 0
    normals[flip] *= -1
    evecs = np.zeros((n, 3, 3))
    evecs[:, :2, 0] = normals[:, :2]
    evecs[:, :2, 1] = evecs2[:, :, 1]
    evecs[:, 2, 2] = 1.0
    evals = np.zeros((n, 3))
    evals[:, 0] = np.clip(evals2[:, 0], 0, None)
    evals[:, 1] = np.clip(evals2[:, 1], 0, None)
    cov = np.zeros((n, 3, 3))
    cov[:, :2, :2] = cov2
    total = evals.sum(axis=1)
    curvature = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 0.0)
    return LocalFeatures(normals, curvature, cov, evals, evecs)


def regularized_covariances(features: LocalFeatures, epsilon: float) -> FloatArray:
    """GICP plane-like covariances: eigenvalues set to (eps, 1, 1) (Segal 2009, Sec. III.B)."""
    return plane_covariances(features.normals, epsilon)


@numba.njit(cache=True, parallel=True)
def _rotated_rows(R, cov, rows):
    out = np.empty((rows.shape[0], 3, 3))
    for n in numba.prange(rows.shape[0]):
        C = cov[rows[n]]
        for i in range(3):
            a0 = R[i, 0] * C[0, 0] + R[i, 1] * C[1, 0] + R[i, 2] * C[2, 0]
            a1 = R[i, 0] * C[0, 1] + R[i, 1] * C[1, 1] + R[i, 2] * C[2, 1]
            a2 = R[i, 0] * C[0, 2] + R[i, 1] * C[1, 2] + R[i, 2] * C[2, 2]
            for j in range(3):
                out[n, i, j] = a0 * R[j, 0] + a1 * R[j, 1] + a2 * R[j, 2]
    return out


def rotate_covariances(R: FloatArray, cov: FloatArray, rows: np.ndarray) -> FloatArray:
    """
    ``R cov[rows] R^T`` for the given rows of an (N, 3, 3) stack, in one compiled pass.

    Numpy's stacked ``matmul`` took 7 ms for 12,000 rows here (two passes and a gathered
    copy), this 0.6 ms; they agree to 1e-15.
    """
    return _rotated_rows(np.ascontiguousarray(R, dtype=np.float64),
                         np.ascontiguousarray(cov, dtype=np.float64),
                         np.ascontiguousarray(rows, dtype=np.int64))


def plane_covariances(normals: Normals, epsilon: float) -> FloatArray:
    """
    ``V diag(eps, 1, 1) V^T = I - (1 - eps) n n^T`` for unit normals n = v_0 (Segal 2009).

    A zero normal (a point without a surface estimate) gives the isotropic ``I``.
    """
    n = np.ascontiguousarray(normals, dtype=np.float64).reshape(-1, 3)
    return _plane_covariances(n, float(epsilon))


@numba.njit(cache=True)
def _plane_covariances(n, epsilon):
    # one pass, no (K, 3, 3) temporaries: 4,000 rows in 0.007 against 0.095 ms for numpy's four
    out = np.empty((n.shape[0], 3, 3))
    c = 1.0 - epsilon
    for r in range(n.shape[0]):
        for i in range(3):
            a = c * n[r, i]
            for j in range(3):
                out[r, i, j] = (1.0 if i == j else 0.0) - a * n[r, j]
    return out


@numba.njit(cache=True)
def _range_filter(points, times, use_times, rmin2, rmax2):
    n = points.shape[0]
    out = np.empty((n, 3))
    tout = np.empty(n if use_times else 0)
    m = 0
    nonfinite = 0
    for r in range(n):
        x, y, z = np.float64(points[r, 0]), np.float64(points[r, 1]), np.float64(points[r, 2])
        ok = np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
        if use_times and not np.isfinite(times[r]):
            ok = False
        if not ok:
            nonfinite += 1
            continue
        d2 = x * x + y * y + z * z
        if d2 < rmin2 or d2 > rmax2:
            continue
        out[m, 0], out[m, 1], out[m, 2] = x, y, z
        if use_times:
            tout[m] = times[r]
        m += 1
    return out[:m], tout[:m], nonfinite


def range_filter(points: Points, times: Optional[FloatArray], min_range: float,
                 max_range: float) -> Tuple[Points, Optional[FloatArray], int]:
    """
    Keep the finite points (and finite times) within [min_range, max_range] of the origin.

    One compiled pass over float32 or float64 (N, 3) points, without the masks and copies of
    a numpy filter; returns (points (M, 3) float64, their times or None, number of rows that
    were not finite).
    """
    use = times is not None
    t = np.ascontiguousarray(times, dtype=np.float64) if use else np.zeros(1)
    pts, tk, bad = _range_filter(points, t, use, float(min_range) ** 2,
                                 float(max_range) ** 2)
    return pts, (tk if use else None), int(bad)
