"""Principal frames and curvatures from quadric fits against analytic surfaces."""

from __future__ import annotations

import numpy as np
import pytest

from rangereg_ros.core.surface import principal_frames


def test_core_surface_sphere(rng):
    R = 2.0
    p = rng.normal(size=(4000, 3))
    p = R * p / np.linalg.norm(p, axis=1, keepdims=True)
    f = principal_frames(p, 20)
    np.testing.assert_allclose(np.median(f.k1), 1 / R, rtol=0.02)
    np.testing.assert_allclose(np.median(f.k2), 1 / R, rtol=0.02)
    assert np.einsum('ij,ij->i', f.normals, p / R).min() > 0.999   # outward unit normals
    assert np.abs(f.gaussian_curvature - 1 / R ** 2).mean() < 0.05 / R ** 2


def test_core_surface_cylinder(rng):
    r = 0.5
    t = rng.uniform(0, 2 * np.pi, 5000)
    z = rng.uniform(-1, 1, 5000)
    p = np.c_[r * np.cos(t), r * np.sin(t), z]
    f = principal_frames(p, 20)
    m = np.abs(z) < 0.8
    assert np.abs(f.k1[m] - 1 / r).mean() < 0.03 / r
    assert np.abs(f.k2[m]).mean() < 0.03 / r
    assert np.median(np.abs(f.r2[m, 2])) > 0.999       # zero curvature along the axis
    radial = np.c_[np.cos(t), np.sin(t), np.zeros_like(t)]
    assert np.einsum('ij,ij->i', f.normals[m], radial[m]).min() > 0.99


def test_core_surface_saddle_and_fundamental_form(rng):
    c = 0.8
    x, y = rng.uniform(-1, 1, (2, 6000))
    p = np.c_[x, y, 0.5 * c * (x * x - y * y)]
    f = principal_frames(p, 20, viewpoint=[0, 0, 10])
    i = int(np.argmin(x * x + y * y))
    # bends away from the +z normal along y (k1 = +c), towards it along x (k2 = -c)
    assert f.k1[i] == pytest.approx(c, rel=0.03) and f.k2[i] == pytest.approx(-c, rel=0.03)
    assert abs(f.r1[i, 1]) > 0.99 and abs(f.r2[i, 0]) > 0.99 and f.normals[i, 2] > 0.99
    # analytic principal curvatures of the Monge patch everywhere inside
    zx, zy, zxx, zyy = c * x, -c * y, c, -c
    W = np.sqrt(1 + zx ** 2 + zy ** 2)
    K = zxx * zyy / W ** 4
    inner = np.all(np.abs(p[:, :2]) < 0.8, axis=1)
    assert np.abs(f.gaussian_curvature[inner] - K[inner]).mean() < 0.03
    n_true = np.c_[-zx, -zy, np.ones_like(x)] / W[:, None]
    assert np.einsum('ij,ij->i', f.normals[inner], n_true[inner]).min() > 0.995
    # Monge patch identity of the first fundamental form: F^2 = (E - 1)(G - 1), E, G >= 1
    np.testing.assert_allclose(f.F ** 2, (f.E - 1) * (f.G - 1), atol=1e-12)
    assert f.E.min() >= 1 and f.G.min() >= 1
    # frames are orthonormal and right-handed
    np.testing.assert_allclose(np.cross(f.normals, f.r1), f.r2, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(f.r1, axis=1), 1, atol=1e-9)


def test_core_surface_query_subset_and_errors(rng):
    p = rng.normal(size=(500, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    full = principal_frames(p, 15)
    sub = principal_frames(p, 15, query=[3, 10, 42])
    np.testing.assert_allclose(sub.k1, full.k1[[3, 10, 42]])
    with pytest.raises(ValueError, match='shape'):
        principal_frames(p[:, :2])
    with pytest.raises(ValueError, match='k_neighbors must be at least 6'):
        principal_frames(p, 3)
    with pytest.raises(ValueError, match='at least k_neighbors'):
        principal_frames(p[:10], 20)
