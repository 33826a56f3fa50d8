"""The compiled normal equations (GICP, point-to-plane) and covariance rotation against numpy."""

from __future__ import annotations

import numpy as np
from rangereg_ros.core.geometry import plane_covariances, rotate_covariances, skew
from rangereg_ros.core.metrics import _gicp_system, _plane_system


def reference_system(p, q, Cs, Ct, w):
    """Segal et al. 2009, Eq. 2, linearised: J = [[p]x, -I], M = w (C_q + C_p)^-1."""
    e = q - p
    Mw = np.linalg.inv(Ct + Cs) * w[:, None, None]
    P = skew(p)
    J = np.concatenate([P, -np.broadcast_to(np.eye(3), P.shape)], axis=2)     # (K, 3, 6)
    H = np.einsum('kai,kab,kbj->ij', J, Mw, J)
    g = np.einsum('kai,kab,kb->i', J, Mw, e)
    return H, g, float(np.einsum('ka,kab,kb->', e, Mw, e))


def test_gicp_kernel_matches_the_numpy_reference():
    rng = np.random.default_rng(11)
    k = 500
    p = rng.normal(0, 10, (k, 3))
    q = p + rng.normal(0, 0.05, (k, 3))
    n = rng.normal(size=(k, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    Cs = R @ plane_covariances(n[::-1], 1e-3) @ R.T
    Ct = plane_covariances(n, 1e-3)
    w = rng.uniform(0.1, 1.0, k)
    H, g, cost = _gicp_system(p, q, Cs, Ct, w)
    H_ref, g_ref, cost_ref = reference_system(p, q, Cs, Ct, w)
    scale = np.abs(H_ref).max()
    assert np.allclose(H, H_ref, rtol=1e-9, atol=1e-10 * scale)
    assert np.allclose(H, H.T, atol=1e-12 * scale)
    assert np.allclose(g, g_ref, rtol=1e-9, atol=1e-10 * np.abs(g_ref).max())
    assert np.isclose(cost, cost_ref, rtol=1e-10)


def test_gicp_kernel_with_isotropic_covariances_is_point_to_point():
    p = np.zeros((1, 3))
    q = np.array([[0.0, 0.0, 1.0]])
    z = np.zeros((1, 3, 3))
    eye = np.eye(3)[None]
    H, g, cost = _gicp_system(p, q, z, eye, np.ones(1))
    assert np.allclose(H[3:, 3:], np.eye(3)) and np.isclose(cost, 1.0)


def test_point_to_plane_kernel_matches_the_numpy_reference():
    """Low 2004: e = n.(p - q), J = [p x n, n]; H = sum w J^T J, g = sum w J^T e."""
    rng = np.random.default_rng(12)
    k = 700
    p = rng.normal(0, 10, (k, 3))
    q = p + rng.normal(0, 0.05, (k, 3))
    n = rng.normal(size=(k, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.1, 1.0, k)
    e = np.einsum('ij,ij->i', p - q, n)
    J = np.hstack([np.cross(p, n), n])
    H_ref, g_ref = (J * w[:, None]).T @ J, (J * w[:, None]).T @ e
    H, g, cost = _plane_system(p, q, n, w)
    scale = np.abs(H_ref).max()
    assert np.allclose(H, H_ref, rtol=1e-9, atol=1e-10 * scale)
    assert np.array_equal(H, H.T)
    assert np.allclose(g, g_ref, rtol=1e-9, atol=1e-10 * np.abs(g_ref).max())
    assert np.isclose(cost, float(np.sum(w * e * e)), rtol=1e-10)


def test_rotated_covariance_rows_match_numpy():
    rng = np.random.default_rng(13)
    cov = rng.normal(size=(50, 3, 3))
    rows = rng.integers(0, 50, 80)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    assert np.allclose(rotate_covariances(R, cov, rows), R @ cov[rows] @ R.T,
                       rtol=0, atol=1e-14)
