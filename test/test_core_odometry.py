"""The LiDAR odometry path of the core pipeline: incremental local map with kept features."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.core.config import load_config
from rangereg_ros.core.geometry import estimate_features, invert, transform_error
from rangereg_ros.odometry import LocalMapConfig, PipelineConfig, ScanPipeline, VoxelMap
from rangereg_ros.sim.simulate import make_sequence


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
    added, _ = vm.update(corner(rng), np.array([3.0, 3.0, 1.5]))
    # featured on insertion, from the map's own voxel hash grid (no k-d tree)
    assert added == len(vm) > 500 and vm.num_pending == 0
    assert vm.compute_pending_features(np.array([3.0, 3.0, 1.5])) == 0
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
    before = {tuple(p): n for p, n in zip(vm.points, vm.features().normals)}
    moved = corner(rng) + [4.0, 0.0, 0.0]
    added, removed = vm.update(moved, np.array([8.0, 3.0, 1.5]))
    assert added > 0 and removed > 0 and vm.num_pending == 0
    f = vm.features()
    assert np.all(np.linalg.norm(vm.points - [8.0, 3.0, 1.5], axis=1) <= 6.0)
    old = np.array([tuple(p) in before for p in vm.points])
    assert 0 < old.sum() < len(vm)
    # eviction moved rows about: every kept point still has its own features
    for p, n in zip(vm.points[old], f.normals[old]):
        assert np.array_equal(before[tuple(p)], n)
    ref = estimate_features(vm.points, 10, viewpoint=np.array([8.0, 3.0, 1.5]))
    new = ~old & (np.abs(ref.normals[:, 2]) > 0.99)           # new floor points
    assert new.sum() > 100 and np.all(np.abs(f.normals[new, 2]) > 0.99)


def test_map_bounds_evict_the_oldest_beyond_max_points(rng):
    cfg = LocalMapConfig(voxel_size=0.5, points_per_voxel=50, max_points=2000)
    vm = VoxelMap(cfg)
    n1, _ = vm.update(corner(rng), np.zeros(3))
    second = corner(rng) + [20.0, 0.0, 0.0]
    added, removed = vm.update(second, np.array([23.0, 3.0, 1.5]))
    assert 1000 < n1 < 2000 and 1000 < added < 2000 and n1 + added > 2000
    # the first corner is older: only its points go, the second stays whole
    assert len(vm) == 2000 and removed == n1 + added - 2000
    assert np.count_nonzero(vm.points[:, 0] > 19.0) == added
    assert vm.grid.num_voxels > 0 and len(vm.grid.points) == len(vm)


def test_map_points_older_than_max_travel_are_dropped(rng):
    """A revisited place is registered against the recent pass, not the first one."""
    cfg = LocalMapConfig(voxel_size=0.5, points_per_voxel=50, max_range=1000.0,
                         max_travel=10.0)
    vm = VoxelMap(cfg)
    vm.update(corner(rng), np.zeros(3))
    for _ in range(5):                        # standing still: nothing expires
        vm.update(corner(rng), np.zeros(3))
    assert vm.travelled == 0.0 and vm.grid.birth.min() == 0
    for k in range(1, 300):                   # then a 3 m step each scan
        vm.update(corner(rng) + [3.0 * k, 0.0, 0.0], np.array([3.0 * k, 0.0, 0.0]))
        # the scans at rest (batches 0-5) stay until 10 m have been travelled since
        assert (vm.grid.birth.min() == 0) == (3.0 * k <= 10.0)
    assert vm.travelled == pytest.approx(3.0 * 299)
    # what is left was inserted within the last 10 m of travel: the last four scans
    assert set(np.unique(vm.grid.birth)) == {301, 302, 303, 304}
    assert vm.points[:, 0].min() >= 3.0 * 296 - 1.0
    # the per-batch record stays bounded by the batches the map still holds
    assert vm._travel_at.shape[0] <= 64


def test_lidar_preset_tracks_a_simulated_sequence(indoor):
    scans, poses = indoor
    pipe = lidar_pipeline()
    assert pipe.incremental and pipe.map.keep_features
    for sc in scans:
        res = pipe.process(sc.points, sc.stamp)
        dt, dr = transform_error(res.T_odom_sensor, poses[sc.index])
        assert dt < 0.03 and np.degrees(dr) < 0.5, (sc.index, dt, np.degrees(dr))
        # the target is the map, searched through the map's own grid as of its last renewal
        level = pipe._target.levels[0]
        assert level.index.grid is pipe.map.grid and len(level) == len(pipe.map)
        assert level.index.max_birth == pipe._target_birth <= pipe.map.grid.inserts - 1
        assert pipe.map.num_pending < 0.01 * len(pipe.map)
        if not res.first:
            # the scan was thinned once, and its registered rows index the filtered scan
            assert res.source_rows is not None and len(res.source_rows) < res.num_valid
            rc = res.residual_cloud()
            rows = res.source_rows[res.registration.correspondences[:, 0]]
            want = res.points[rows] @ res.T_odom_sensor[:3, :3].T + res.T_odom_sensor[:3, 3]
            assert np.allclose(rc[:, :3], want)


def test_a_deferred_map_update_gives_the_same_poses_and_map(indoor):
    scans, _ = indoor
    now, later = lidar_pipeline(), lidar_pipeline()
    later.defer_map_update = True
    for i, sc in enumerate(scans[:6]):
        map_before = now.map.points.copy()
        a = now.process(sc.points, sc.stamp)
        b = later.process(sc.points, sc.stamp)
        assert np.array_equal(a.T_odom_sensor, b.T_odom_sensor)
        # the scan waits for flush_map (or the next process), which reports its time
        assert later._pending_map is not None and np.array_equal(later.map.points, map_before)
        if i % 2:
            assert later.flush_map() > 0.0 and later.flush_map() == 0.0
            assert np.array_equal(later.map.points, now.map.points)
    assert np.array_equal(later.map_points(), now.map_points())     # map_points flushes


def test_lazy_map_features_are_computed_for_the_matched_points_only(indoor):
    scans, _ = indoor
    eager = lidar_pipeline(**{'local_map.lazy_features': False})
    lazy = lidar_pipeline(**{'local_map.lazy_features': True})
    for sc in scans[:8]:
        a = eager.process(sc.points, sc.stamp)
        b = lazy.process(sc.points, sc.stamp)
        # a point is featured from the map points inserted with it or before, as at its
        # insertion: the same poses and maps (until evictions thin a neighbourhood)
        np.testing.assert_array_equal(a.T_odom_sensor, b.T_odom_sensor)
    np.testing.assert_array_equal(eager.map.points, lazy.map.points)
    assert eager.map.num_pending < 0.05 * len(eager.map)
    pending = lazy.map.num_pending
    assert 0.3 * len(lazy.map) < pending < len(lazy.map)      # most points never read
    done = np.flatnonzero(~lazy.map._pending)
    np.testing.assert_allclose(lazy.map.features().covariances[done],
                               eager.map.features().covariances[done], rtol=0, atol=1e-12)
    assert lazy.map.ensure_features(done) == 0                  # nothing left to do
    assert lazy.map.ensure_features() > 0                       # every row (a whole read)
    assert lazy.map.num_pending == eager.map.num_pending        # those without 3 neighbours
    # all the same but the few that lacked neighbours at insertion (featured when retried)
    differ = np.abs(lazy.map.features().covariances
                    - eager.map.features().covariances).max(axis=(1, 2)) > 1e-12
    assert np.count_nonzero(differ) <= 1e-3 * len(lazy.map)


def test_no_k_d_tree_is_built_over_the_incremental_map(indoor):
    scans, _ = indoor
    pipe = lidar_pipeline()
    for sc in scans[:4]:
        pipe.process(sc.points, sc.stamp)
        assert pipe._target.levels[0]._tree is None


def test_the_incremental_target_hides_degenerate_scans_until_renewal(indoor):
    scans, _ = indoor
    pipe = lidar_pipeline(**{'local_map.rebuild_fraction': 0.5})
    for sc in scans[:3]:
        pipe.process(sc.points, sc.stamp)
        # a scan that constrained every direction is searched from the next scan on
        assert pipe._target_birth == pipe.map.grid.inserts - 1
    # a scan that took part of its pose from the prior waits for the next renewal
    grid = pipe.map.grid
    for sc in scans[3:5]:
        res = pipe.process(sc.points, sc.stamp)
        pipe._add_to_map(res.points[res.source_rows] @ res.T_odom_sensor[:3, :3].T
                         + res.T_odom_sensor[:3, 3] + [0.0, 0.0, 0.3],
                         res.T_odom_sensor[:3, 3], True, constrained=False)
        assert pipe._target_birth == grid.inserts - 2
    shown = grid.birth == grid.inserts - 3          # the first one, since renewed
    assert shown.any() and np.all(pipe._target.levels[0].nearest(grid.points[shown], 0.05)[0]
                                  == 0.0)
    late = grid.birth > pipe._target_birth
    assert late.any() and pipe._target.levels[0].index.max_birth == pipe._target_birth
    d, j = pipe._target.levels[0].nearest(grid.points[late], 0.05)
    assert not np.any(np.isin(j[np.isfinite(d)], np.flatnonzero(late)))
    assert np.all(grid.nearest(grid.points[late], 0.05)[0] == 0.0)


def test_a_sampled_map_target_is_rebuilt_only_after_enough_map_changes(indoor):
    scans, _ = indoor

    def sampled(frac):
        cfg = PipelineConfig().with_overrides({'max_range': 30.0, 'local_map.voxel_size': 0.5,
                                               'local_map.rebuild_fraction': frac})
        return ScanPipeline(load_config('point_to_plane'), cfg)

    every, lazy = sampled(0.0), sampled(0.5)
    assert not every.incremental
    rebuilt = {'every': 0, 'lazy': 0}
    for sc in scans[:6]:
        for name, pipe in (('every', every), ('lazy', lazy)):
            before = pipe._target
            pipe.process(sc.points, sc.stamp)
            rebuilt[name] += pipe._target is not before
    assert rebuilt['every'] == 6 and 1 <= rebuilt['lazy'] < 6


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
