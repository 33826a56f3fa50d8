"""The ROS-free frame logic: static transform tree, base-frame poses, twist, covariances."""

from __future__ import annotations

from conftest import pose
import numpy as np
import pytest
from rangereg_ros.core.geometry import invert, matrix_to_quat, se3_exp
from rangereg_ros.odometry import ScanPipeline
from rangereg_ros.odometry.config import PipelineConfig
from rangereg_ros.odometry.frames import (adjoint, BaseTracker, body_twist, check_frames,
                                          FrameError, pose_covariance, registration_covariance,
                                          rigid_transform, TransformTree, twist_covariance,
                                          UNKNOWN_VARIANCE)
from scipy.spatial.transform import Rotation

X = pose(0.4, -0.1, 0.9, 0.02, -0.3, 1.2)       # T_base_sensor: translation and rotation


def _set(tree, parent, child, T):
    tree.set_transform(parent, child, T[:3, 3], matrix_to_quat(T[:3, :3])[0])


# --------------------------------------------------------------------------- tree
def test_chains_compose_in_both_directions():
    tree = TransformTree()
    A, B = pose(0.1, 0.2, 0.3, yaw=0.5), pose(-0.2, 0.0, 0.5, roll=0.3, pitch=0.1)
    _set(tree, 'base_link', 'mount', A)
    _set(tree, '/mount', 'lidar', B)            # a leading slash is the same frame
    _set(tree, 'base_link', 'imu', pose(z=0.1))
    np.testing.assert_allclose(tree.lookup('base_link', 'lidar'), A @ B, atol=1e-12)
    np.testing.assert_allclose(tree.lookup('lidar', 'base_link'), invert(A @ B), atol=1e-12)
    np.testing.assert_allclose(tree.lookup('imu', 'lidar'), invert(pose(z=0.1)) @ A @ B,
                               atol=1e-12)
    np.testing.assert_allclose(tree.lookup('lidar', 'lidar'), np.eye(4))
    assert tree.explain('base_link', 'lidar') == ''


def test_unknown_and_unconnected_frames_are_explained():
    tree = TransformTree()
    _set(tree, 'base_link', 'lidar', X)
    _set(tree, 'world', 'tower', X)
    assert tree.lookup('base_link', 'camera') is None
    assert "'camera'" in tree.explain('base_link', 'camera')
    assert tree.lookup('base_link', 'tower') is None
    assert 'not connected' in tree.explain('base_link', 'tower')


@pytest.mark.parametrize('parent,child,t,q,reason', [
    ('lidar', 'base_link', (0, 0, 0), (0, 0, 0, 1), 'loop'),
    ('mount', 'base_link', (0, 0, 0), (0, 0, 0, 1), 'loop'),
    ('lidar', 'lidar', (0, 0, 0), (0, 0, 0, 1), 'own parent'),
    ('base_link', '', (0, 0, 0), (0, 0, 0, 1), 'empty frame'),
    ('base_link', 'cam', (0, 0, 0), (0, 0, 0, 2), 'not unit'),
    ('base_link', 'cam', (0, 0, 0), (0, 0, 0, 0), 'not unit'),
    ('base_link', 'cam', (np.nan, 0, 0), (0, 0, 0, 1), 'NaN'),
    ('base_link', 'cam', (0, 0, 0), (0, np.inf, 0, 1), 'NaN or inf'),
])
def test_bad_transforms_are_refused_and_leave_the_tree_as_it_was(parent, child, t, q, reason):
    tree = TransformTree()
    _set(tree, 'base_link', 'mount', pose(x=0.1))
    _set(tree, 'mount', 'lidar', X)
    before = (tree.version, tree.frames(), tree.lookup('base_link', 'lidar'))
    with pytest.raises(FrameError, match=reason):
        tree.set_transform(parent, child, t, q)
    assert (tree.version, tree.frames()) == before[:2]
    np.testing.assert_array_equal(tree.lookup('base_link', 'lidar'), before[2])


def test_nearly_unit_quaternion_is_normalised_and_a_frame_may_be_reparented():
    T = rigid_transform((1, 2, 3), (0, 0, 0.001, 1.003))
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    tree = TransformTree()
    _set(tree, 'base_link', 'lidar', X)
    _set(tree, 'mount', 'lidar', pose(x=1.0))       # the latest parent wins, as in tf2
    assert tree.lookup('base_link', 'lidar') is None
    np.testing.assert_allclose(tree.lookup('mount', 'lidar'), pose(x=1.0))


# --------------------------------------------------------------------------- base poses
def _base_run(xi_b, n=5, dt=0.1):
    """World poses of a base moving with the body twist xi_b = (omega, v), and its sensor's."""
    W_b0 = pose(2.0, -1.0, 0.3, yaw=0.7)
    W_b = [W_b0 @ se3_exp(np.asarray(xi_b) * dt * k) for k in range(n)]
    return W_b, [W @ X for W in W_b]


def test_odometry_base_pose_and_twist_from_sensor_poses():
    xi_b = np.array([0.0, 0.0, 0.3, 1.5, 0.2, 0.0])       # yaw rate, forward + sideways
    W_b, W_s = _base_run(xi_b)
    tracker = BaseTracker()
    for k, W in enumerate(W_s):
        out = tracker.update(10.0 + 0.1 * k, invert(W_s[0]) @ W, X)
        # T_odom_base = X T_odom_sensor X^-1 = the base motion since the start
        np.testing.assert_allclose(out.T_odom_base, invert(W_b[0]) @ W_b[k], atol=1e-12)
        assert out.T_map_base is None and out.T_map_odom is None
        if k == 0:
            assert out.twist is None and np.all(np.diag(out.twist_covariance) == UNKNOWN_VARIANCE)
        else:
            np.testing.assert_allclose(out.twist, np.r_[xi_b[3:], xi_b[:3]], atol=1e-9)
        np.testing.assert_allclose(out.T_out_ref, X)
        assert np.all(np.diag(out.pose_covariance) > 0)


def test_localization_reseed_jumps_map_to_odom_and_keeps_odom_continuous():
    tracker = BaseTracker(localization=True)
    T_map_s = [pose(1.0 + 0.1 * k, 2.0, 0.0, yaw=0.1 * k) @ X for k in range(3)]
    outs = [tracker.update(1.0 + 0.1 * k, T, X) for k, T in enumerate(T_map_s)]
    np.testing.assert_allclose(outs[0].T_map_odom, np.eye(4))   # odom = map until a re-seed
    tracker.reseed()
    T_new = pose(-3.0, 5.0, 0.0, yaw=2.0) @ X
    out = tracker.update(1.3, T_new, X)
    np.testing.assert_allclose(out.T_odom_base, outs[-1].T_odom_base, atol=1e-12)
    np.testing.assert_allclose(out.T_map_odom @ out.T_odom_base, T_new @ invert(X), atol=1e-12)
    assert out.twist is None                                     # unknown across a re-seed
    out = tracker.update(1.4, T_new @ invert(X) @ pose(x=0.1) @ X, X)   # 0.1 m forward
    np.testing.assert_allclose(out.twist[:3], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.T_map_odom @ out.T_odom_base, out.T_map_base, atol=1e-12)


# --------------------------------------------------------------------------- covariances
def test_pose_covariance_matches_sampled_left_perturbations(rng):
    L = rng.normal(size=(6, 6)) * 0.02
    C = L @ L.T
    T = pose(3.0, -2.0, 1.0, roll=0.2, yaw=1.0)
    got = pose_covariance(C, T, floor=0.0)
    xi = rng.multivariate_normal(np.zeros(6), C, size=40000)
    # exp(xi) T: rotation exp(omega) R (the error rotation is omega, in header axes), position
    # exp(omega) p + V(omega) v, with V = I + O(|omega|) (0.02 here, inside the tolerance)
    dp = Rotation.from_rotvec(xi[:, :3]).apply(T[:3, 3]) - T[:3, 3] + xi[:, 3:]
    np.testing.assert_allclose(got, np.cov(np.c_[dp, xi[:, :3]].T),
                               atol=0.05 * np.abs(got).max())


def test_twist_covariance_is_the_body_frame_pose_covariance_over_dt_squared():
    C = np.diag([1e-4, 2e-4, 3e-4, 1e-3, 2e-3, 3e-3])
    got = twist_covariance(C, np.eye(4), 0.1, floor=0.0)
    np.testing.assert_allclose(np.diag(got), np.r_[C.diagonal()[3:], C.diagonal()[:3]] / 0.01)
    T = pose(yaw=np.pi / 2)
    got = twist_covariance(C, T, 0.1, floor=0.0)
    # rotated into the body: x and y swap
    assert got[0, 0] == pytest.approx(2e-3 / 0.01) and got[1, 1] == pytest.approx(1e-3 / 0.01)


def test_covariances_are_never_all_zero():
    tracker = BaseTracker(min_variance=1e-6)
    out = tracker.update(0.0, np.eye(4), X)               # first scan: no registration
    np.testing.assert_allclose(np.diag(out.pose_covariance), 1e-6)
    planar = np.zeros((6, 6))
    planar[2, 2] = planar[3, 3] = planar[4, 4] = 1e-4     # yaw, x, y only
    out = tracker.update(0.1, pose(x=0.1), X, planar)
    assert np.all(np.diag(out.pose_covariance) >= 1e-6)
    assert np.all(np.diag(out.twist_covariance) >= 1e-6 / 0.01 - 1e-12)
    bad = np.full((6, 6), np.inf)
    assert np.all(np.diag(pose_covariance(bad, np.eye(4), 1e-6)) == UNKNOWN_VARIANCE)


def test_previous_reference_covariance_is_moved_into_the_odom_frame():
    class Reg:
        covariance = np.diag([1e-4] * 3 + [1e-2] * 3)
        T_target_source = pose(x=1.0)

    class Res:
        registration = Reg()
        T_odom_sensor = pose(5.0, 0.0, 0.0, yaw=0.5)

    T_prev = Res.T_odom_sensor @ invert(Reg.T_target_source)
    A = adjoint(T_prev)
    np.testing.assert_allclose(registration_covariance(Res(), 'previous'),
                               A @ Reg.covariance @ A.T)
    np.testing.assert_allclose(registration_covariance(Res(), 'local_map'), Reg.covariance)


def test_adjoint_conjugates_twists():
    xi = np.array([0.1, -0.2, 0.3, 1.0, 2.0, -0.5])
    np.testing.assert_allclose(X @ se3_exp(xi) @ invert(X), se3_exp(adjoint(X) @ xi),
                               atol=1e-12)
    np.testing.assert_allclose(body_twist(np.eye(4), se3_exp(xi), 2.0),
                               np.r_[xi[3:], xi[:3]] / 2.0, atol=1e-12)


@pytest.mark.parametrize('odom,base,map_,loc,reason', [
    ('', 'base_link', 'map', False, 'odom_frame is empty'),
    ('odom', 'odom', 'map', False, 'both'),
    ('odom', 'base_link', 'odom', True, 'must differ'),
    ('odom', 'base_link', '', True, 'map_frame is empty'),
])
def test_frame_parameters_that_cannot_form_a_tree(odom, base, map_, loc, reason):
    with pytest.raises(FrameError, match=reason):
        check_frames(odom, base, map_, loc)
    check_frames('odom', 'base_link', 'map', True)
    check_frames('odom', '', 'odom', False)       # map_frame unused in odometry


# --------------------------------------------------------------------------- pipeline
def test_pipeline_reseed_moves_the_pose_and_stops_the_motion_prior(rng):
    cfg = PipelineConfig(reference='previous', min_points=10)
    pipe = ScanPipeline(config=cfg)
    from conftest import room_scan
    pipe.process(room_scan(np.eye(4)), 1.0)
    pipe.process(room_scan(pose(x=0.1), seed=1), 1.1)
    T = pose(4.0, 1.0, 0.0, yaw=0.3)
    pipe.reseed(T)                  # not a model: a new trajectory starting at T
    assert not pipe.initialized and pipe.last_stamp is None
    np.testing.assert_allclose(pipe.predict(0.0), T)
    with pytest.raises(ValueError, match='finite'):
        pipe.reseed(np.full((4, 4), np.nan))
