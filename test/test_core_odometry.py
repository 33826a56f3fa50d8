"""The LiDAR odometry path of the core pipeline: incremental local map with kept features."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.core.config import load_config
from rangereg_ros.core.geometry import estimate_features, invert, transform_error
from rangereg_ros.odometry import LocalMapConfig, PipelineConfig, ScanPipeline, VoxelMap
from rangereg_ros.sim.simulate import make_sequence
from scipy.spatial import cKDTree


def corner(rng, n=3000):
    """Points on a floor and two walls (a room corner), 1 cm noise."""
    u = rng.uniform(0.0, 6.0, (n, 2))
    third = n // 3
    floor = np.column_stack([u[:third], np.zeros(third)])
    wall_x = np.column_stack([np.zeros(third), u[third:2 * third]])
    wall_y = np.column_stack([u[2 * third:, 0], np.zeros(n - 2 * third), u[2 * third:, 1]])
    return np.concatenate([floor, wall_x, wall_y]) + rng.normal(0, 0.01, (n, 3))


@pytest.fixture(scope='module')
def indoor():
    seq = make_sequence('indoor', 'vlp16', frames=12, seed=2)
    scans = list(seq.scans())
    stamps, poses = seq.ground_truth()
    return scans, poses


def lidar_pipeline(**pipe):
    cfg = PipelineConfig().with_overrides({'max_range': 30.0, 'local_map.voxel_size': 0.5,
                                           **pipe})
    return ScanPipeline(load_config('lidar_odometry'), cfg)


def test_map_features_are_the_pca_of_the_k_nearest_map_points(rng):
    vm = VoxelMap(LocalMapConfig(voxel_size=0.5, points_per_voxel=50), keep_features=True)
    vm.update(corner(rng), np.array([3.0, 3.0, 1.5]))
    assert vm.num_pending == len(vm) > 500
    assert vm.compute_pending_features(cKDTree(vm.points), 10, np.array([3.0, 3.0, 1.5])) \
        == len(vm)
    assert vm.num_pending == 0
    ref = estimate_features(vm.points, 10, viewpoint=np.array([3.0, 3.0, 1.5]))
    got = vm.features()
    assert np.allclose(got.covariances, ref.covariances, atol=1e-12)
    assert np.allclose(got.eigenvalues, ref.eigenvalues, atol=1e-9)
    assert np.allclose(got.curvature, ref.curvature, atol=1e-9)
    assert np.allclose(got.normals, ref.normals, atol=1e-6)
    # normals face the viewpoint: the floor's point up, the walls' inwards
    floor = vm.points[:, 2] < 0.03
    assert np.all(got.normals[floor & (vm.points[:, 0] > 0.5) & (vm.points[:, 1] > 0.5), 2]
                  > 0.99)


def test_features_stay_with_their_points_when_the_map_is_bounded(rng):
    cfg = LocalMapConfig(voxel_size=0.5, points_per_voxel=50, max_range=6.0)
    vm = VoxelMap(cfg, keep_features=True)
    vm.update(corner(rng), np.array([3.0, 3.0, 1.5]))
    vm.compute_pending_features(cKDTree(vm.points), 10, np.zeros(3))
    before = {tuple(p): n for p, n in zip(vm.points, vm.features().normals)}
    moved = corner(rng) + [4.0, 0.0, 0.0]
    added, removed = vm.update(moved, np.array([8.0, 3.0, 1.5]))
    assert added > 0 and removed > 0 and 0 < vm.num_pending <= added
    f = vm.features()
    old = ~vm._pending
    assert np.all(np.linalg.norm(vm.points - [8.0, 3.0, 1.5], axis=1) <= 6.0)
    for p, n in zip(vm.points[old], f.normals[old]):
        assert np.array_equal(before[tuple(p)], n)
    assert np.all(f.covariances[vm._pending] == 0.0)      # filled by the next rebuild


def test_lidar_preset_tracks_a_simulated_sequence(indoor):
    scans, poses = indoor
    pipe = lidar_pipeline()
    assert pipe.incremental and pipe.map.keep_features
    for sc in scans:
        res = pipe.process(sc.points, sc.stamp)
        dt, dr = transform_error(res.T_odom_sensor, poses[sc.index])
        assert dt < 0.03 and np.degrees(dr) < 0.5, (sc.index, dt, np.degrees(dr))
        # points wait for their features until the target is next rebuilt
        assert pipe.map.num_pending <= pipe._map_changes
        if not res.first:
            # the scan was thinned once, and its registered rows index the filtered scan
            assert res.source_rows is not None and len(res.source_rows) < res.num_valid
            rc = res.residual_cloud()
            rows = res.source_rows[res.registration.correspondences[:, 0]]
            want = res.points[rows] @ res.T_odom_sensor[:3, :3].T + res.T_odom_sensor[:3, 3]
            assert np.allclose(rc[:, :3], want)


def test_target_is_rebuilt_only_after_enough_map_changes(indoor):
    scans, _ = indoor
    every = lidar_pipeline(**{'local_map.rebuild_fraction': 0.0})
    lazy = lidar_pipeline(**{'local_map.rebuild_fraction': 0.5})
    rebuilt = {'every': 0, 'lazy': 0}
    for sc in scans[:6]:
        for name, pipe in (('every', every), ('lazy', lazy)):
            before = pipe._target
            pipe.process(sc.points, sc.stamp)
            rebuilt[name] += pipe._target is not before
    assert rebuilt['every'] == 6 and 1 <= rebuilt['lazy'] < 6
    # a deferred rebuild still features every point once it happens
    assert lazy.map.num_pending <= lazy._map_changes


def test_a_bad_scan_leaves_the_incremental_map_untouched(indoor):
    scans, _ = indoor
    clean, hit = lidar_pipeline(), lidar_pipeline()
    for sc in scans[:3]:
        clean.process(sc.points, sc.stamp)
        hit.process(sc.points, sc.stamp)
    n, feats, target = len(hit.map), hit.map.features().covariances.copy(), hit._target
    line = np.column_stack([np.linspace(1, 5, 200), np.zeros(200), np.zeros(200)])
    with pytest.raises(ValueError, match='collinear'):
        hit.process(line, scans[3].stamp - 0.05)
    assert len(hit.map) == n and hit._target is target
    assert np.array_equal(hit.map.features().covariances, feats)
    for sc in scans[3:6]:
        a = clean.process(sc.points, sc.stamp)
        b = hit.process(sc.points, sc.stamp)
        assert np.array_equal(a.T_odom_sensor, b.T_odom_sensor)


def test_reconfigure_keeps_the_map_and_refeatures_it(indoor):
    scans, poses = indoor
    pipe = lidar_pipeline()
    for sc in scans[:4]:
        pipe.process(sc.points, sc.stamp)
    n = len(pipe.map)
    reg = load_config('lidar_odometry', {'convergence.max_iterations': 20})
    assert pipe.reconfigure(reg, pipe.config) is False
    assert len(pipe.map) == n and pipe.map.num_pending == 0
    res = pipe.process(scans[4].points, scans[4].stamp)
    assert transform_error(res.T_odom_sensor, poses[4])[0] < 0.03
    n = len(pipe.map)
    # a non-incremental configuration on the same pipeline re-prepares the whole map
    assert pipe.reconfigure(load_config('point_to_plane'), pipe.config) is False
    assert not pipe.incremental and len(pipe.map) == n
    res = pipe.process(scans[5].points, scans[5].stamp)
    assert transform_error(invert(poses[5]) @ res.T_odom_sensor, np.eye(4))[0] < 0.03
