"""The compiled feature kernels against numpy and LAPACK (the slow references)."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.core.geometry import estimate_features, symmetric_eig3
from scipy.spatial import cKDTree


def _covariances(rng, n):
    """Neighbourhood-like covariances: planes, lines, blobs, plus exact degenerate cases."""
    shapes = np.array([[1, 0.5, 0.01], [1, 1e-3, 1e-3], [1, 1, 1]])   # plane, line, blob
    x = rng.normal(size=(n, 10, 3)) * shapes[rng.integers(0, 3, n)][:, None, :]
    d = x - x.mean(axis=1, keepdims=True)
    a = np.matmul(d.transpose(0, 2, 1), d) / 10
    special = [np.eye(3), np.diag([1.0, 1.0, 2.0]), np.diag([2.0, 1.0, 1.0]), np.zeros((3, 3))]
    return np.concatenate([a, np.stack(special)])


def test_symmetric_eig3_matches_lapack():
    a = _covariances(np.random.default_rng(1), 5000)
    w, v = symmetric_eig3(a)
    w_ref, v_ref = np.linalg.eigh(a)
    scale = np.abs(w_ref).max(axis=1, keepdims=True) + 1e-300
    # the trigonometric cubic solution is accurate to about 1e-11 of the largest eigenvalue
    # (measured worst case 2.3e-11, on nearly repeated small eigenvalues of line-like points)
    assert np.all(np.abs(w - w_ref) <= 1e-9 * scale)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    # a unit vector with A v = lambda_min v (the sign and, where repeated, the choice are free)
    resid = np.einsum('nij,nj->ni', a, v) - w_ref[:, :1] * v
    assert np.all(np.linalg.norm(resid, axis=1) <= 1e-8 * scale[:, 0])
    unique = (w_ref[:, 1] - w_ref[:, 0]) > 1e-6 * scale[:, 0]
    assert unique.sum() > 3000
    assert np.allclose(np.abs(np.einsum('ij,ij->i', v, v_ref[:, :, 0]))[unique], 1.0, atol=1e-9)


@pytest.mark.parametrize('k', [3, 10])
def test_estimate_features_match_the_gathered_numpy_pca(k):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-5, 5, (3000, 3)) * [1.0, 1.0, 0.05]
    f = estimate_features(pts, k, viewpoint=np.array([0.0, 0.0, 10.0]))
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.matmul(d.transpose(0, 2, 1), d) / k
    w, v = np.linalg.eigh(cov)
    toward = np.einsum('ij,ij->i', v[:, :, 0], [0.0, 0.0, 10.0] - pts)
    n_ref = v[:, :, 0] * np.sign(toward)[:, None]
    assert np.allclose(f.covariances, cov, atol=1e-12)
    assert np.allclose(f.eigenvalues, np.clip(w, 0, None), atol=1e-10)
    assert np.allclose(f.normals, n_ref, atol=1e-8)
    assert np.allclose(f.curvature, np.clip(w, 0, None)[:, 0] / w.sum(axis=1), atol=1e-10)
