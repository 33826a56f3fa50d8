"""Accuracy on the shared real scans against their ground truth (issue 2)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import assert_transform_close, DATA_DIR
from rangereg_ros.core import io, load_config, Registration, RegistrationError
from rangereg_ros.eval.datasets import bunny_relative, read_bun_conf

BUNNY = DATA_DIR / 'stanford_bunny_scans'
OUTDOOR = DATA_DIR / 'koide3_gicp_outdoor_pair'


@pytest.fixture(scope='module')
def bunny():
    poses = read_bun_conf(BUNNY / 'bun.conf')
    scans = {name: io.read_points(BUNNY / f'{name}.ply') for name in poses}
    return scans, poses


def perturbed(T, source, angle_deg, shift_m, seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
    c = source.mean(0) @ T[:3, :3].T + T[:3, 3]
    d = rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = c - R @ c + shift_m * d / np.linalg.norm(d)
    return P @ T


def test_bun_conf_convention_puts_scans_on_the_reconstruction(bunny):
    """p_world = R(q)^T p + t: 95 % of bun045 lies within 1 mm of the mesh vertices."""
    from scipy.spatial import cKDTree
    from rangereg_ros.core.geometry import transform_points
    scans, poses = bunny
    mesh = io.read_mesh(BUNNY / 'reconstruction' / 'bun_zipper_res2.ply')
    pts = transform_points(poses['bun045'], scans['bun045'])
    d = np.abs(mesh.closest_points(pts[::20]).distances)
    assert np.mean(d < 0.001) > 0.95
    del cKDTree


@pytest.mark.parametrize('target,source', [('bun000', 'bun045'), ('bun000', 'bun315'),
                                           ('bun045', 'bun090'), ('bun180', 'ear_back'),
                                           ('top2', 'ear_back')])
@pytest.mark.parametrize('angle,shift', [(10, 0.005), (30, 0.02)])
def test_default_aligns_bunny_pairs(bunny, target, source, angle, shift):
    scans, poses = bunny
    T_gt = bunny_relative(poses, target, source)
    init = perturbed(T_gt, scans[source], angle, shift, seed=angle)
    res = Registration(load_config('default')).register(scans[source], scans[target], init)
    assert_transform_close(res.T_target_source, T_gt, 0.002, 1.0)
    assert res.converged and res.fitness > 0.3


def test_every_scan_to_the_reconstructed_mesh(bunny):
    """Scan -> TriangleMesh target in the world frame of bun.conf, 10 deg and 10 mm off."""
    scans, poses = bunny
    mesh = io.read_mesh(BUNNY / 'reconstruction' / 'bun_zipper_res2.ply')
    reg = Registration(load_config('default'))
    target = reg.prepare_target(mesh)
    worst = (0.0, 0.0)
    for i, (name, T_world_scan) in enumerate(sorted(poses.items())):
        init = perturbed(T_world_scan, scans[name], 10.0, 0.010, seed=i)
        res = reg.register(scans[name], target, init)
        assert_transform_close(res.T_target_source, T_world_scan, 0.0003, 0.1)
        from rangereg_ros.core.geometry import transform_error
        dt, dr = transform_error(res.T_target_source, T_world_scan)
        worst = (max(worst[0], dt), max(worst[1], np.degrees(dr)))
    print(f'worst scan-to-mesh error: {worst[0] * 1000:.3f} mm, {worst[1]:.4f} deg')


def test_outdoor_lidar_pair_from_identity():
    target = io.read_points(OUTDOOR / '251370668.pcd')
    source = io.read_points(OUTDOOR / '251371071.pcd')
    T_gt = np.loadtxt(OUTDOOR / 'T_target_source.txt')
    res = Registration(load_config('default')).register(source, target, np.eye(4))
    assert_transform_close(res.T_target_source, T_gt, 0.02, 0.3)


def test_disjoint_clouds_raise_a_clear_error(bunny):
    scans, _ = bunny
    far = scans['bun045'] + [10.0, 0.0, 0.0]
    with pytest.raises(RegistrationError, match='correspondences within'):
        Registration(load_config('default')).register(far, scans['bun000'])
