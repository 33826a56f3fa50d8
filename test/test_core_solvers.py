"""The four closed forms agree with each other and never return a reflection."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rangereg_ros.core.metrics import METRICS
from rangereg_ros.core.solvers import closed_form_solve, SOLVERS

CLOSED = ['svd', 'quaternion', 'orthonormal', 'dual_quaternion']


def _case(kind, rng):
    if kind == 'general':
        p = rng.normal(size=(60, 3))
    elif kind == 'planar':          # coplanar points: rank-2 cross-covariance
        p = rng.normal(size=(60, 3))
        p[:, 2] = 0.0
    elif kind == 'nearly_planar':
        p = rng.normal(size=(60, 3))
        p[:, 2] *= 1e-6
    elif kind == 'nearly_collinear':
        t = rng.normal(size=(60, 1))
        p = t * np.array([1.0, 2.0, 3.0]) + 1e-2 * rng.normal(size=(60, 3))
    elif kind == 'few':
        p = rng.normal(size=(3, 3))
    R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
    t = rng.normal(size=3) * 5
    return p, p @ R.T + t, R, t


def test_registry_lists_all_closed_forms_and_iteratives():
    assert set(CLOSED) | {'linearized', 'gauss_newton'} == set(SOLVERS.names())


def test_metrics_ask_the_solvers_which_apply():
    """Closed forms minimise point-to-point only; the iterative solvers any metric."""
    assert {n for n in SOLVERS.names() if SOLVERS.get(n).closed_form} == set(CLOSED)
    assert METRICS.get('point_to_point').solvers == set(SOLVERS.names())
    for name in ('point_to_plane', 'symmetric', 'plane_to_plane'):
        assert METRICS.get(name).solvers == {'linearized', 'gauss_newton'}, name
        assert METRICS.create(name).solvers == METRICS.get(name).solvers


@pytest.mark.parametrize('kind', ['general', 'planar', 'nearly_planar', 'nearly_collinear',
                                  'few'])
@pytest.mark.parametrize('seed', range(5))
def test_closed_forms_agree_on_exact_correspondences(kind, seed):
    rng = np.random.default_rng(seed)
    p, q, R, t = _case(kind, rng)
    w = rng.uniform(0.2, 1.0, size=len(p))
    results = {n: closed_form_solve(n, p, q, w) for n in CLOSED}
    for n, T in results.items():
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-9), n
        assert np.allclose(T[:3, :3], R, atol=1e-9) and np.allclose(T[:3, 3], t, atol=1e-8), (
            n, np.abs(T[:3, :3] - R).max())
    ref = results['svd']
    for n, T in results.items():
        assert np.abs(T - ref).max() < 1e-9, n


@pytest.mark.parametrize('seed', range(5))
def test_closed_forms_agree_on_noisy_weighted_data(seed):
    """Same optimum of sum w |R p + t - q|^2 for all four (Eggert et al. 1997)."""
    rng = np.random.default_rng(100 + seed)
    p, q, _, _ = _case('general', rng)
    q += 0.05 * rng.normal(size=q.shape)
    w = rng.uniform(0.0, 1.0, size=len(p))
    Ts = [closed_form_solve(n, p, q, w) for n in CLOSED]
    for T in Ts[1:]:
        assert np.abs(T - Ts[0]).max() < 1e-9


@pytest.mark.parametrize('name', CLOSED)
def test_reflection_is_never_returned(name):
    """
    Never return a reflection on mirror-image data (Umeyama 1991).

    The least-squares orthogonal matrix is a reflection (det -1); every solver must return
    the best proper rotation instead.
    """
    rng = np.random.default_rng(7)
    p = rng.normal(size=(40, 3))
    q = p * np.array([1.0, 1.0, -1.0])            # reflection through z = 0
    T = closed_form_solve(name, p, q)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-9)
    ref = closed_form_solve('svd', p, q)
    cost = np.sum((p @ T[:3, :3].T + T[:3, 3] - q) ** 2)
    ref_cost = np.sum((p @ ref[:3, :3].T + ref[:3, 3] - q) ** 2)
    assert cost == pytest.approx(ref_cost, rel=1e-9)


@pytest.mark.parametrize('name', CLOSED)
def test_planar_mode_recovers_yaw_only(name):
    rng = np.random.default_rng(3)
    p = rng.normal(size=(30, 3))
    yaw = 0.7
    R = Rotation.from_euler('z', yaw).as_matrix()
    q = p @ R.T + np.array([0.3, -0.2, 0.0])
    T = closed_form_solve(name, p, q, planar=True)
    assert np.allclose(T[:3, :3], R, atol=1e-9)
    assert np.allclose(T[:3, 3], [0.3, -0.2, 0.0], atol=1e-9)


def test_solver_rejects_bad_shapes_and_zero_weights():
    from rangereg_ros.core.types import RegistrationError
    with pytest.raises(ValueError, match=r'\(N, 3\)'):
        closed_form_solve('svd', np.zeros((5, 2)), np.zeros((5, 2)))
    with pytest.raises(RegistrationError, match='weights'):
        closed_form_solve('quaternion', np.ones((5, 3)), np.ones((5, 3)), np.zeros(5))
