"""Nonrigid motion: large bends, stretches and 2-D curves against ground truth."""

from __future__ import annotations

from conftest import DATA_DIR
import numpy as np
import pytest

from rangereg_ros.core.nonrigid import NonrigidMotion
from rangereg_ros.core.nonrigid_soft import curve_frames, soft_assignment_field
from rangereg_ros.sim.face import mouth_depth, smile


def _sheet(rng, n):
    return np.c_[rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n), np.zeros(n)]


def _bend(p, angle):
    """Roll the sheet isometrically about an axis parallel to y (total angle ``angle``)."""
    r = 2.0 / angle
    th = p[:, 0] / r
    return np.c_[r * np.sin(th), p[:, 1], r * (1 - np.cos(th)) + p[:, 2]]


def test_nonrigid_fish_curve_beats_cpd():
    fish = DATA_DIR / 'cpd_nonrigid_probreg'
    x = np.loadtxt(fish / 'fish_source.txt')
    y = np.loadtxt(fish / 'fish_target.txt')
    est = NonrigidMotion().fit(x, y)
    r = est.result_
    e = np.linalg.norm(r.moved - y, axis=1)
    none = np.linalg.norm(x - y, axis=1).mean()
    # no motion 0.49, pycpd (alpha = beta = 2) 0.038
    assert e.mean() < 0.02 and e.mean() < 0.05 * none, (e.mean(), none)
    assert r.displacement.shape == (91, 2) and r.normals.shape == (91, 2)
    # the same 91 samples, moved: the soft assignment is one to one, no closest-point levels
    assert r.summary()['start'] == 'soft' and est.fine_levels_ == 0
    np.testing.assert_allclose(np.einsum('ij,ij->i', r.r1, r.normals), 0, atol=1e-9)
    np.testing.assert_allclose(est.predict(x[:5]), r.displacement[:5], atol=1e-9)
    assert set(r.fields()) == {'x', 'y', 'dx', 'dy', 'magnitude', 'dilation', 'divergence'}
    with pytest.raises(ValueError, match=r'shape \(N, 2\)'):
        est.predict(np.zeros((3, 3)))


def test_nonrigid_curve_frames_of_a_circle():
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    p = 2.0 * np.c_[np.cos(th), np.sin(th)]
    fr = curve_frames(p, 7)
    np.testing.assert_allclose(np.abs(np.einsum('ij,ij->i', fr.normals, p / 2.0)), 1, atol=1e-6)
    np.testing.assert_allclose(np.abs(fr.k1), 0.5, rtol=0.01)
    np.testing.assert_allclose(np.einsum('ij,ij->i', fr.tangents[0], fr.normals), 0,
                               atol=1e-12)


def test_nonrigid_soft_assignment_recovers_a_smooth_warp():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (300, 2))
    y = x + 0.3 * np.c_[np.sin(2 * x[:, 1]), np.cos(2 * x[:, 0])]
    W, s2, n, _, _ = soft_assignment_field(x, y, x[::5], 1.0, 0.01, outlier=0.0,
                                           iterations=150)
    from rangereg_ros.core.nonrigid_soft import gaussian_basis
    moved = x + gaussian_basis(x, x[::5], 1.0) @ W
    err = np.linalg.norm(moved - y, axis=1).mean()
    assert err < 0.1 * np.linalg.norm(y - x, axis=1).mean(), err
    assert s2 < 1e-2 and 1 < n <= 150


def test_nonrigid_large_bend_recovered():
    """A 180-degree roll of a sheet, independent samples: closest points alone fail."""
    rng = np.random.default_rng(0)
    b = _sheet(rng, 1200)
    a = _bend(_sheet(rng, 1200), np.pi)
    gt = _bend(b, np.pi)
    # the start from the coarse soft-assignment field (kept whenever it ends nearer the
    # after-surface than the start from no motion)
    est = NonrigidMotion(max_centres=100, soft_preference=1.0).fit(b, a)
    err = np.linalg.norm(est.result_.moved - gt, axis=1).mean()
    none = np.linalg.norm(b - gt, axis=1).mean()
    # closest points from no motion alone settle in a squeezed local minimum
    plain = NonrigidMotion(max_centres=100, soft_stage=False).fit(b, a)
    err_plain = np.linalg.norm(plain.result_.moved - gt, axis=1).mean()
    # no motion 0.25 m; pycpd about 0.04 m on the 2000-point bench
    assert est.start_ == 'soft'
    assert err < 0.03 and err < 0.6 * err_plain, (err, err_plain, none)
    # bending: judged isometric (held by the isometric prior)
    assert est.stretch_ is not None and est.stretch_ < est.config_.stretch_threshold


def test_nonrigid_stretch_detected_and_not_held_isometric():
    """A sheet stretched by 1.4 along x and bent: the isometric prior must switch off."""
    rng = np.random.default_rng(2)
    b = _sheet(rng, 1000)
    a0 = _sheet(rng, 1000)
    a = _bend(a0 * [1.4, 1.0, 1.0], np.radians(90)) * 1.0
    gt = _bend(b * [1.4, 1.0, 1.0], np.radians(90))
    est = NonrigidMotion(max_centres=80).fit(b, a)
    assert est.stretch_ > 0.08
    err = np.linalg.norm(est.result_.moved - gt, axis=1).mean()
    held = NonrigidMotion(max_centres=80, dilation_target='isometric').fit(b, a)
    err_held = np.linalg.norm(held.result_.moved - gt, axis=1).mean()
    assert err < 0.15 * np.linalg.norm(b - gt, axis=1).mean(), (err, err_held)
    assert err <= err_held + 1e-9, (err, err_held)
    assert abs(np.median(est.result_.dilation) - 1.4) < 0.15


def test_nonrigid_localised_motion_does_not_slide_the_rest():
    """A bump on part of an unevenly sampled surface: the still part must not slide."""
    rng = np.random.default_rng(4)

    def surf(n, uneven):
        x = 2.0 * np.sqrt(rng.uniform(0, 1, n)) - 1.0 if uneven else rng.uniform(-1, 1, n)
        y = rng.uniform(-1, 1, n)
        return np.c_[x, y, 0.2 * np.sin(2 * x) * np.cos(2 * y)]

    def bump(p):
        w = np.exp(-np.sum((p[:, :2] - [0.5, 0.0]) ** 2, axis=1) / (2 * 0.2 ** 2))
        return p + 0.08 * w[:, None] * np.array([0.0, 0.0, 1.0])

    b = surf(1200, False)
    a = bump(surf(1200, True))
    gt = bump(b)
    still = np.linalg.norm(gt - b, axis=1) < 1e-3
    kw = dict(max_centres=80, iterations=24)
    est = NonrigidMotion(**kw).fit(b, a)
    # free: neither the coarse levels' tangential penalty nor the still prior
    free = NonrigidMotion(coarse_tangential=0.0, still_weight=0.0, **kw).fit(b, a)
    slide = np.linalg.norm(est.result_.displacement[still], axis=1).mean()
    slide_free = np.linalg.norm(free.result_.displacement[still], axis=1).mean()
    assert slide < 0.7 * slide_free, (slide, slide_free)
    e = np.linalg.norm(est.result_.moved - gt, axis=1).mean()
    e_free = np.linalg.norm(free.result_.moved - gt, axis=1).mean()
    # better than the free field (0.015) and, since the still prior, just below no motion
    # (0.0053 against 0.0055): the bump's own sampling bias remains
    assert e < e_free, (e, e_free)
    assert e < np.linalg.norm(b - gt, axis=1).mean(), e


def test_nonrigid_smile_on_the_real_face_beats_no_motion():
    """
    A 6 mm smile on the real face scan (bench/nonrigid.py's case): most of the face is still.

    The first still test (zero-motion distance) misses much of the still face; the second
    (the fitted field does not lower the local distance there) holds it, and the field then
    beats leaving the surface still (bench, 2000 points: 0.221 mm against 0.230; 0.234
    without the second test).
    """
    face = np.loadtxt(DATA_DIR / 'cpd_nonrigid_probreg' / 'face-x.txt')
    zm = mouth_depth(face)
    perm = np.random.default_rng(1).permutation(face.shape[0])
    b, a = face[perm[:2000]], smile(face[perm[2000:4000]], 6.0, zm)
    gt = smile(b, 6.0, zm)
    still = np.linalg.norm(gt - b, axis=1) < 0.01
    est = NonrigidMotion().fit(b, a)
    once = NonrigidMotion(still_gain=0.0).fit(b, a)
    assert any(h.get('still_refit') for h in est.history_)
    assert not any(h.get('still_refit') for h in once.history_)
    e, e_once = (np.linalg.norm(m.result_.moved - gt, axis=1) for m in (est, once))
    none = np.linalg.norm(b - gt, axis=1).mean()
    assert e[still].mean() < 0.75 * e_once[still].mean(), (e[still].mean(), e_once[still].mean())
    assert e.mean() < e_once.mean() and e.mean() < none, (e.mean(), e_once.mean(), none)
