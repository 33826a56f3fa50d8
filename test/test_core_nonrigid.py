"""Nonrigid Gaussian-RBF motion: recovery of known fields, dilation, config, errors."""

from __future__ import annotations

import numpy as np
import pytest

from rangereg_ros.core.config import ParamSpec
from rangereg_ros.core.nonrigid import analyze_motion, MotionConfig, NonrigidMotion
from rangereg_ros.core.types import ConfigError


def _patch(rng, n):
    """Independent samples of the smooth surface z = 0.2 sin(2x) cos(2y) on [-1, 1]^2."""
    x, y = rng.uniform(-1, 1, (2, n))
    return np.c_[x, y, 0.2 * np.sin(2 * x) * np.cos(2 * y)]


CENTRES = np.array([[-0.5, -0.5, 0.0], [0.5, -0.4, 0.1], [0.0, 0.5, 0.0], [0.6, 0.6, -0.1]])
# Mostly along the surface normal: tangential motion of a smooth surface is only weakly
# observable from independently sampled surfaces (the aperture problem), see test below.
WEIGHTS = np.array([[0.01, 0.0, 0.08], [-0.01, 0.01, -0.06], [0.0, -0.01, 0.07],
                    [0.01, 0.01, -0.05]])
TANGENTIAL = np.array([[0.05, 0.0, 0.0], [-0.04, 0.06, 0.0], [0.0, -0.05, 0.0],
                       [0.06, 0.03, 0.0]])


def grbf_field(p, sigma=0.45, weights=WEIGHTS):
    """Evaluate a known Gaussian-RBF motion field (the model class of the estimator)."""
    d2 = np.sum((p[:, None, :] - CENTRES[None]) ** 2, axis=2)
    return np.exp(-d2 / (2 * sigma ** 2)) @ weights


@pytest.fixture(scope='module')
def field_fit():
    rng = np.random.default_rng(3)
    before = _patch(rng, 1500)
    after_src = _patch(rng, 1500)              # sampled independently of `before`
    after = after_src + grbf_field(after_src)
    results = {}
    for method in ('full', 'small_deformation'):
        est = NonrigidMotion(method=method, max_centres=80, max_fit_points=1500,
                             iterations=30)
        results[method] = est.fit(before, after)
    return before, results


@pytest.mark.parametrize('method', ['full', 'small_deformation'])
def test_core_nonrigid_recovers_known_grbf_field(field_fit, method):
    before, results = field_fit
    est = results[method]
    truth = grbf_field(before)
    mag = np.linalg.norm(truth, axis=1)
    e = est.result_.displacement - truth
    inner = np.all(np.abs(before[:, :2]) < 0.85, axis=1)   # away from the open border
    # Along the normal the field is recovered closely; tangentially a smooth surface gives
    # only weak evidence (aperture problem), so the full vector is held to a looser bound.
    e_normal = np.abs(np.einsum('ij,ij->i', e, est.result_.normals))
    assert e_normal[inner].mean() < 0.05 * mag.mean(), (e_normal[inner].mean(), mag.mean())
    err = np.linalg.norm(e, axis=1)
    assert err[inner].mean() < 0.5 * mag.mean(), (err[inner].mean(), mag.mean())
    # the field generalises to held-out points of the before-surface
    held = _patch(np.random.default_rng(9), 300)
    held = held[np.all(np.abs(held[:, :2]) < 0.85, axis=1)]
    e_held = np.linalg.norm(est.predict(held) - grbf_field(held), axis=1)
    assert e_held.mean() < 0.5 * mag.mean()
    assert e_held.mean() < 1.5 * err[inner].mean()
    np.testing.assert_allclose(est.transform(held), held + est.predict(held))
    # moved points lie on the after-surface
    assert np.sqrt(np.mean(est.result_.residual ** 2)) < 0.01


def test_core_nonrigid_per_point_outputs(field_fit):
    before, results = field_fit
    r = results['full'].result_
    n = before.shape[0]
    for name in ('displacement', 'matched', 'normals', 'r1', 'r2'):
        assert getattr(r, name).shape == (n, 3), name
    for name in ('residual', 'k1', 'k2', 'dilation', 'divergence', 'normal_residual',
                 'matched_index'):
        assert getattr(r, name).shape == (n,), name
    np.testing.assert_allclose(np.einsum('ij,ij->i', r.r1, r.normals), 0, atol=1e-9)
    # a mild field: dilation near 1 and ~ 1 + divergence (small-deformation relation)
    assert 0.7 < r.dilation.min() and r.dilation.max() < 1.3
    assert np.abs(r.dilation - (1 + r.divergence)).mean() < 0.02
    assert np.abs(r.dilation - 1).max() > 1e-3    # ... but not trivially 1
    assert np.degrees(np.median(r.normal_residual)) < 5.0
    s = r.summary()
    assert s['points'] == n and s['max_displacement'] >= s['mean_displacement'] > 0
    assert s['dilation_min'] <= s['dilation_max'] and s['time_s'] > 0
    f = r.fields()
    assert list(f) == ['x', 'y', 'z', 'dx', 'dy', 'dz', 'magnitude', 'dilation', 'divergence']
    assert all(v.shape == (n,) for v in f.values())


def test_core_nonrigid_dilation_of_known_stretch():
    """A linear stretch diag(1.1, 1.2, 1) of a sheet: dilation 1.32, divergence 0.3."""
    rng = np.random.default_rng(4)
    before = np.c_[rng.uniform(-1, 1, (1200, 2)), np.zeros(1200)]
    after = before * [1.1, 1.2, 1.0]
    cfg = MotionConfig(dilation_weight=0.0, max_centres=60, sigma=0.8, affine=True)
    r = analyze_motion(before, after, cfg, correspondences='rows')
    inner = np.all(np.abs(before[:, :2]) < 0.8, axis=1)
    assert abs(np.median(r.dilation[inner]) - 1.32) < 0.01
    assert abs(np.median(r.divergence[inner]) - 0.30) < 0.01
    e = np.linalg.norm(r.displacement - (after - before), axis=1)[inner]
    assert e.mean() < 0.003 and e.max() < 0.02


def test_core_nonrigid_homothetic_dilation_from_curvature():
    """A sphere scaled by 1.2 (independent samples): K'/K gives dilation 1.44."""
    rng = np.random.default_rng(5)

    def sphere(n):
        p = rng.normal(size=(n, 3))
        return p / np.linalg.norm(p, axis=1, keepdims=True)

    before, after = sphere(1500), 1.2 * sphere(1500)
    r = analyze_motion(before, after, {'max_centres': 60, 'iterations': 25,
                                       'dilation_weight': 1.0, 'dilation_target': 'curvature',
                                       'curvature_threshold': 0.3})
    assert abs(np.median(r.dilation) - 1.44) < 0.05
    assert abs(np.median(np.linalg.norm(r.moved, axis=1)) - 1.2) < 0.01


def test_core_nonrigid_tangential_motion_with_known_pairs():
    """Tangential motion is recovered exactly from pairs (and only partly without them)."""
    rng = np.random.default_rng(10)
    before = _patch(rng, 1000)
    truth = grbf_field(before, weights=TANGENTIAL)
    est = NonrigidMotion(max_centres=80, smoothness=1e-5).fit(before, before + truth,
                                                              correspondences='rows')
    err = np.linalg.norm(est.result_.displacement - truth, axis=1)
    assert err.mean() < 0.02 * np.linalg.norm(truth, axis=1).mean()


def test_core_nonrigid_regularisation_limits_field():
    rng = np.random.default_rng(6)
    before = _patch(rng, 800)
    after = before + grbf_field(before)
    stiff = NonrigidMotion(smoothness=1e4, smoothness_start=1e4, max_centres=40,
                           iterations=5, dilation_weight=0, normal_weight=0).fit(before, after)
    loose = NonrigidMotion(max_centres=40, iterations=10).fit(before, after)
    assert (np.abs(stiff.result_.displacement).mean()
            < 0.1 * np.abs(loose.result_.displacement).mean())


def test_core_nonrigid_given_pairs_and_callback():
    rng = np.random.default_rng(7)
    before = _patch(rng, 600)
    after = before + grbf_field(before)
    seen = []
    est = NonrigidMotion(max_centres=50, callback=seen.append)
    pairs = np.c_[np.arange(0, 600, 2), np.arange(0, 600, 2)]
    est.fit(before, after, correspondences=pairs)
    assert seen and seen[-1]['iteration'] == est.n_iter_
    assert {'rms', 'moved', 'smoothness', 'elapsed_s'} <= set(seen[0])
    err = np.linalg.norm(est.result_.displacement - grbf_field(before), axis=1)
    assert err.mean() < 0.1 * np.linalg.norm(grbf_field(before), axis=1).mean()
    assert est.centres_.shape[1] == 3 and est.weights_.shape == (est.centres_.shape[0], 3)


def test_core_nonrigid_config_schema_and_errors():
    specs = MotionConfig.specs()
    assert all(isinstance(s, ParamSpec) and s.name.startswith('motion.') for s in specs)
    by = {s.name: s for s in specs}
    assert by['motion.method'].choices == ('full', 'small_deformation')
    assert by['motion.max_centres'].type is int and by['motion.sigma'].type is float
    cfg = MotionConfig.from_dict({'motion.sigma': '0.02', 'iterations': 7,
                                  'motion': {'method': 'small_deformation'}})
    assert (cfg.sigma, cfg.iterations, cfg.method) == (0.02, 7, 'small_deformation')
    assert MotionConfig.from_dict(cfg.flatten()) == cfg
    with pytest.raises(ConfigError, match='motion.sigmaa'):
        MotionConfig.from_dict({'sigmaa': 1.0})
    with pytest.raises(ConfigError, match='motion.method'):
        MotionConfig(method='rigid')
    with pytest.raises(ConfigError, match='motion.max_centres'):
        MotionConfig.from_dict({'max_centres': 1})
    with pytest.raises(ConfigError, match='motion.iterations expects an integer'):
        MotionConfig.from_dict({'iterations': 'many'})


def test_core_nonrigid_bad_input():
    good = _patch(np.random.default_rng(0), 100)
    with pytest.raises(ValueError, match='`before` to have shape'):
        NonrigidMotion().fit(good[:, :2], good)
    bad = good.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match='`after` contains NaN'):
        NonrigidMotion().fit(good, bad)
    with pytest.raises(ValueError, match='at least'):
        NonrigidMotion().fit(good[:5], good)
    with pytest.raises(ValueError, match='out of range'):
        NonrigidMotion().fit(good, good, correspondences=[[0, 0], [1, 1], [2, 2], [100, 3]])
    with pytest.raises(ValueError, match="'rows' needs surfaces of equal size"):
        NonrigidMotion().fit(good, good[:50], correspondences='rows')
    with pytest.raises(RuntimeError, match='not fitted'):
        NonrigidMotion().predict(good)


def test_core_nonrigid_prealign_with_icp():
    """A rigid motion on top of a mild field: the core ICP pre-alignment takes it out."""
    pytest.importorskip('rangereg_ros.core.icp')
    rng = np.random.default_rng(8)
    before = _patch(rng, 1500)
    src = _patch(rng, 1500)
    ang = np.radians(20.0)
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    t = np.array([0.3, -0.2, 0.1])
    after = (src + 0.5 * grbf_field(src)) @ R.T + t
    est = NonrigidMotion(prealign=True, max_centres=60, iterations=25).fit(before, after)
    truth = (before + 0.5 * grbf_field(before)) @ R.T + t
    T = est.T_after_before_
    ang_est = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    assert abs(ang_est - 20.0) < 3.0
    inner = np.all(np.abs(before[:, :2]) < 0.85, axis=1)
    e = est.result_.moved - truth
    n_after = est.result_.normals @ R.T      # before normals carried by the rigid part
    e_normal = np.abs(np.einsum('ij,ij->i', e, n_after))
    assert e_normal[inner].mean() < 0.005
    assert np.linalg.norm(e, axis=1)[inner].mean() < 0.1


def test_core_nonrigid_motionless_uneven_surface_gives_no_motion(field_fit):
    rng = np.random.default_rng(5)
    before = _patch(rng, 1500)
    # the same surface, sampled independently and unevenly (denser towards +x)
    after = _patch(rng, 1500)
    after[:, 0] = 2.0 * np.sqrt(rng.uniform(0.0, 1.0, 1500)) - 1.0
    after[:, 2] = 0.2 * np.sin(2 * after[:, 0]) * np.cos(2 * after[:, 1])
    kw = dict(max_centres=80, max_fit_points=1500, iterations=30)
    free = NonrigidMotion(zero_motion_check=False, still_weight=0.0, coarse_tangential=0.0,
                          **kw).fit(before, after)
    held = NonrigidMotion(zero_motion_check=False, **kw).fit(before, after)
    checked = NonrigidMotion(**kw).fit(before, after)
    drift = np.linalg.norm(free.result_.displacement, axis=1).mean()
    assert drift > 0.003, drift       # sampling alone makes the free field slide
    # the still prior holds most of it (the surfaces coincide everywhere) ...
    held_drift = np.linalg.norm(held.result_.displacement, axis=1).mean()
    assert held_drift < 0.5 * drift, (held_drift, drift)
    # ... and the check discards the rest
    assert checked.zero_motion_
    assert np.abs(checked.result_.displacement).max() < 1e-12
    assert np.abs(checked.predict(before[:10])).max() < 1e-12
    # ... while a real motion passes the check
    for est in field_fit[1].values():
        assert not est.zero_motion_
