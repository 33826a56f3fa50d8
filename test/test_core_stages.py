"""Every registered variant of every stage works in a full pipeline with known truth."""

import dataclasses

import numpy as np
import pytest

from conftest import assert_transform_close, pose, room_scan
from rangereg_ros.core.config import default_config
from rangereg_ros.core.icp import Registration
from rangereg_ros.core.matching import MATCHERS
from rangereg_ros.core.metrics import METRICS
from rangereg_ros.core.rejection import REJECTORS
from rangereg_ros.core.sampling import SAMPLERS
from rangereg_ros.core.weighting import WEIGHTERS

T_WORLD_TARGET = pose(0.2, -0.3, 0.1, yaw=0.3)
T_WORLD_SOURCE = pose(0.32, -0.22, 0.12, roll=0.01, pitch=-0.02, yaw=0.34)
T_GT = np.linalg.inv(T_WORLD_TARGET) @ T_WORLD_SOURCE


@pytest.fixture(scope='module')
def scans():
    target = room_scan(T_WORLD_TARGET, seed=1)
    source = room_scan(T_WORLD_SOURCE, seed=2)
    return source, target


@pytest.fixture(scope='module')
def dense_scans():
    """Point-to-point needs a dense target (sparse rings bias it, as kiss-icp notes)."""
    return (room_scan(T_WORLD_SOURCE, n_az=720, n_el=64, seed=2),
            room_scan(T_WORLD_TARGET, n_az=720, n_el=64, seed=1))


def _align(scans, overrides, trans_tol=0.01, rot_tol=0.2):
    source, target = scans
    cfg = default_config().with_overrides({'schedule.scales': [1.0], **overrides})
    res = Registration(cfg).register(source, target, np.eye(4))
    assert_transform_close(res.T_target_source, T_GT, trans_tol, rot_tol)
    assert res.num_correspondences >= 6 and 0 < res.fitness <= 1
    return res


@pytest.mark.parametrize('name', SAMPLERS.names())
def test_every_sampler(scans, name):
    extra = {'sampling.random.ratio': 0.2} if name == 'random' else {}
    if not SAMPLERS.get(name).dense:   # sparse samplers select source points (R-L 2001)
        extra['sampling.apply_to'] = 'source'
    _align(scans, {'sampling.method': name, **extra})


@pytest.mark.parametrize('name', MATCHERS.names())
def test_every_matcher(scans, name):
    extra = {}
    if name == 'projection':   # a 360 x 32 spinning scan: spherical image of the target
        extra = {'matching.projection.width': 360, 'matching.projection.height': 32,
                 'sampling.apply_to': 'source'}
    _align(scans, {'matching.method': name, **extra})


@pytest.mark.parametrize('name', WEIGHTERS.names())
def test_every_weighter(scans, name):
    robust = 'scale_estimate' in {f.name for f in dataclasses.fields(WEIGHTERS.get(name))}
    extra = {f'weighting.{name}.scale_estimate': 'mad'} if robust else {}
    _align(scans, {'weighting.method': name, **extra})


@pytest.mark.parametrize('name', REJECTORS.names())
def test_every_rejector(scans, name):
    _align(scans, {'rejection.methods': ['max_distance', name]})


def test_rejectors_combine_in_order(scans):
    chain = ['max_distance', 'trimmed', 'one_to_one', 'inconsistent_pairs']
    res = _align(scans, {'rejection.methods': chain})
    single = _align(scans, {'rejection.methods': ['max_distance']})
    assert res.num_correspondences < single.num_correspondences


@pytest.mark.parametrize('metric,solver', [(m, s) for m in METRICS.names()
                                           for s in sorted(METRICS.get(m).solvers)])
def test_every_metric_solver_pair(scans, dense_scans, metric, solver):
    if metric == 'point_to_point':   # full-resolution target, sampled source
        _align(dense_scans, {'metric': metric, 'solver': solver, 'sampling.apply_to': 'source',
                             'convergence.max_iterations': 60})
    else:
        _align(scans, {'metric': metric, 'solver': solver, 'convergence.max_iterations': 60})


def test_planar_dof_keeps_roll_pitch_z_fixed():
    T_src = pose(0.25, 0.1, 0.0, yaw=0.08)
    source, target = room_scan(T_src, seed=3), room_scan(np.eye(4), seed=4)
    cfg = default_config().with_overrides({'dof': 'planar'})
    res = Registration(cfg).register(source, target)
    T = res.T_target_source
    assert abs(T[2, 3]) < 1e-12 and abs(T[2, 0]) < 1e-12 and abs(T[2, 1]) < 1e-12
    assert_transform_close(T, T_src, 0.01, 0.2)


def test_2d_input_is_accepted_with_planar_preset():
    from rangereg_ros.core.config import load_config
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    r = 3.0 + 0.4 * np.sin(3 * t) + 0.2 * np.cos(5 * t)
    target = np.stack([r * np.cos(t), r * np.sin(t)], 1)
    yaw, tx, ty = 0.05, 0.1, -0.05
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    # source = target points seen from the moved sensor: p_source = R^T (p - t)
    source = (target[::2] - [tx, ty]) @ R + 0.002 * rng.normal(size=(360, 2))
    res = Registration(load_config('planar_2d')).register(source, target)
    T_gt = pose(tx, ty, 0.0, yaw=yaw)
    assert_transform_close(res.T_target_source, T_gt, 0.01, 0.3)


def test_result_carries_history_covariance_and_degeneracy(scans):
    res = _align(scans, {})
    assert res.history and res.history[-1]['iteration'] == res.iterations
    assert res.covariance.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
    assert res.residuals.shape == (res.num_correspondences,) == res.weights.shape
    assert res.correspondences.shape == (res.num_correspondences, 2)
    assert res.degeneracy.condition_number < 1e3 and not res.degeneracy.degenerate


def test_degeneracy_flags_a_corridor():
    """Two parallel walls y = +-1.5: tx, tz and the rotation about y are unobservable."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-10, 10, 6000)
    z = rng.uniform(-1, 1, 6000)
    side = np.where(rng.uniform(size=6000) < 0.5, -1.5, 1.5)
    target = np.stack([x, side, z], 1)
    source = target + [0.05, 0.0, 0.0] + 0.001 * rng.normal(size=target.shape)
    res = Registration(default_config()).register(source, target)
    assert res.degeneracy.degenerate
    weak = res.degeneracy.weak_directions            # orthonormal rows spanning the weak space
    for axis in (1, 3, 5):                           # ry, tx, tz lie in the weak subspace
        e = np.eye(6)[axis]
        assert np.linalg.norm(weak @ e) > 0.99, (axis, weak)
    assert np.linalg.norm(weak @ np.eye(6)[4]) < 0.1  # ty (across the corridor) is strong


def test_init_is_projected_onto_so3_and_results_stay_rigid(scans):
    """
    Project a slightly non-rigid init onto SO(3) and return a rigid result.

    A tracker composes poses; rounding drift in the init must not grow (it did: x1.5 per
    scan through invert(), until the pose was 13 % non-orthonormal after 26 scans).
    """
    source, target = scans
    init = np.eye(4)
    init[:3, :3] *= 1.0 + 1e-4                     # slightly off SO(3), as drift leaves it
    res = Registration(default_config()).register(source, target, init)
    R = res.T_target_source[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12
    assert_transform_close(res.T_target_source, T_GT, 0.01, 0.2)


def test_init_that_is_not_rigid_is_refused(scans):
    source, target = scans
    init = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match='init_T_target_source` is not a rigid transform'):
        Registration(default_config()).register(source, target, init)


def test_icp_loop_stops_on_a_pose_it_has_visited():
    """Gauss-Newton steps that cycle (period 2-4) stop instead of running to the limit."""
    from rangereg_ros.core.icp import _revisited
    T0 = pose(0.1, 0.2, 0.0, yaw=0.3)
    step = pose(1e-4, yaw=1e-3)
    T1, T2 = step @ T0, np.linalg.inv(step) @ step @ T0         # back where it was
    assert _revisited(T2, [T0, T1], 1e-5, 1e-5)
    assert not _revisited(T2, [T1], 1e-5, 1e-5)              # the previous pose: the step test
    assert not _revisited(step @ T1, [T0, T1], 1e-5, 1e-5)


def test_the_solution_s_pairs_are_the_last_iteration_s_at_the_final_pose(scans, monkeypatch):
    # one search per iteration and none after: the last iteration's pairs, re-evaluated at
    # the final pose, give the result's residuals (point-to-point: the pairs' distances)
    from rangereg_ros.core.matching import ClosestPointMatcher
    searches = []
    call = ClosestPointMatcher.__call__

    def counted(self, *a, **k):
        searches.append(1)
        return call(self, *a, **k)
    monkeypatch.setattr(ClosestPointMatcher, '__call__', counted)
    source, target = scans
    cfg = default_config().with_overrides({'schedule.scales': [1.0],
                                           'metric': 'point_to_point', 'solver': 'svd',
                                           'sampling.apply_to': 'source'})
    res = Registration(cfg).register(source, target, np.eye(4))
    assert len(searches) == res.iterations
    T = res.T_target_source
    moved = source[res.correspondences[:, 0]] @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(res.residuals, np.linalg.norm(
        moved - target[res.correspondences[:, 1]], axis=1), rtol=0, atol=1e-12)
