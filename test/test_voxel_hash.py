"""The voxel hash grid against a k-d tree (the slow reference), through inserts and removals."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.core.matching import TargetLevel
from rangereg_ros.core.voxel_hash import GridView, VoxelHashGrid
from scipy.spatial import cKDTree


@pytest.fixture(scope='module')
def churned():
    """Build a grid by 25 rounds of inserting a slab of points and dropping 5 % of all."""
    rng = np.random.default_rng(7)
    g = VoxelHashGrid(0.8, 6, capacity=16)
    for _ in range(25):
        g.insert(rng.uniform(-12, 12, (1500, 3)) * [1.0, 1.0, 0.2])
        g.remove(rng.random(len(g)) < 0.05)
    return g, rng


def test_each_voxel_keeps_at_most_per_voxel_points(churned):
    g, _ = churned
    _, counts = np.unique(np.floor(g.points / 0.8).astype(np.int64), axis=0, return_counts=True)
    assert counts.max() <= 6 and counts.shape[0] == g.num_voxels
    assert len(g) == g.points.shape[0] > 5000


@pytest.mark.parametrize('radius', [0.3, 0.8, 2.0])
def test_nearest_is_exact_within_the_radius(churned, radius):
    g, rng = churned
    q = rng.uniform(-13, 13, (4000, 3)) * [1.0, 1.0, 0.3]
    d, j = g.nearest(q, radius)
    d_ref, j_ref = cKDTree(g.points).query(q, distance_upper_bound=radius)
    hit = np.isfinite(d_ref)
    assert 0.1 < hit.mean() < 1.0
    assert np.array_equal(np.isfinite(d), hit) and np.all(j[~hit] == -1)
    assert np.allclose(d[hit], d_ref[hit], atol=1e-12)
    assert np.allclose(np.linalg.norm(g.points[j[hit]] - q[hit], axis=1), d[hit], atol=1e-12)


@pytest.mark.parametrize('radius', [0.5, 1.0, 2.5])
def test_knn_matches_the_tree_within_the_radius(churned, radius):
    g, rng = churned
    q = g.points[rng.choice(len(g), 1500, replace=False)]
    d, j = g.knn(q, 8, radius)
    d_ref, _ = cKDTree(g.points).query(q, k=8, distance_upper_bound=radius)
    assert np.array_equal(np.isfinite(d), np.isfinite(d_ref))
    ok = np.isfinite(d_ref)
    assert np.allclose(d[ok], d_ref[ok], atol=1e-12) and np.all(j[~ok] == -1)
    assert np.all(np.diff(np.where(ok, d, np.inf), axis=1)[ok[:, 1:]] >= 0)


def test_remove_reports_the_row_moves_for_callers_data():
    rng = np.random.default_rng(3)
    g = VoxelHashGrid(1.0, 50)
    pts = rng.uniform(-5, 5, (300, 3))
    assert g.insert(pts).all()
    tags = np.arange(300)                        # per-row data of a caller
    drop = rng.random(300) < 0.4
    donors, holes = g.remove(drop)
    tags[holes] = tags[donors]
    tags = tags[:len(g)]
    assert len(g) == 300 - drop.sum()
    assert np.array_equal(g.points, pts[tags]) and not drop[tags].any()
    assert np.array_equal(np.sort(tags), np.flatnonzero(~drop))
    # queries still find every kept point at distance 0
    d, j = g.nearest(pts[~drop], 0.5)
    assert np.all(d == 0.0) and np.array_equal(np.sort(tags[j]), np.flatnonzero(~drop))


def test_a_target_level_answers_through_the_given_index(churned):
    g, rng = churned
    level = TargetLevel(g.points, index=g)
    q = rng.uniform(-12, 12, (500, 3)) * [1.0, 1.0, 0.2]
    d, j = level.nearest(q, 0.8)
    d_ref, _ = level.tree.query(q, distance_upper_bound=0.8)
    assert np.array_equal(np.isfinite(d), np.isfinite(d_ref))
    assert np.allclose(d[np.isfinite(d)], d_ref[np.isfinite(d)])


def test_a_view_hides_the_points_of_later_insertions():
    g = VoxelHashGrid(1.0, 10)
    g.insert(np.array([[0.2, 0.2, 0.2]]))
    g.insert(np.array([[0.25, 0.2, 0.2]]))            # nearer the query, but later
    q = np.array([[0.3, 0.2, 0.2]])
    assert g.nearest(q, 0.5)[1][0] == 1
    d, j = GridView(g, 0).nearest(q, 0.5)
    assert j[0] == 0 and np.isclose(d[0], 0.1)
    assert GridView(g, 1).nearest(q, 0.5)[1][0] == 1


def test_bad_input_is_refused_with_the_reason():
    g = VoxelHashGrid(0.5, 4)
    with pytest.raises(ValueError, match='non-finite'):
        g.insert(np.array([[0.0, np.nan, 1.0]]))
    g.insert(np.zeros((3, 3)))
    with pytest.raises(ValueError, match='finite radius'):
        g.nearest(np.zeros((1, 3)), np.inf)
    with pytest.raises(ValueError, match='> 0'):
        g.knn(np.zeros((1, 3)), 2, 0.0)
    with pytest.raises(ValueError, match=r'shape \(2,\), need \(3,\)'):
        g.remove(np.zeros(2, dtype=bool))
    with pytest.raises(ValueError, match='edge'):
        VoxelHashGrid(0.0, 4)


def test_a_point_target_answers_gated_queries_from_its_own_grid():
    rng = np.random.default_rng(11)
    pts = rng.uniform(-2, 2, (20000, 3)) * [1.0, 1.0, 0.005]    # a slab, 2.8 cm spacing
    level = TargetLevel(pts)
    q = rng.uniform(-2.1, 2.1, (3000, 3)) * [1.0, 1.0, 0.02]
    tree = cKDTree(pts)
    for gate in (0.05, 0.08, 0.02, 0.15):         # 0.02 and 0.15 leave [edge/2, 2 edge]: rebuilt
        d, j = level.nearest(q, gate)
        d_ref, j_ref = tree.query(q, distance_upper_bound=gate)
        hit = np.isfinite(d_ref)
        assert 0.1 < hit.mean() < 1.0 and np.array_equal(np.isfinite(d), hit)
        assert np.allclose(d[hit], d_ref[hit], atol=1e-12) and np.all(j[~hit] == -1)
        assert level._grid.edge == pytest.approx(gate if gate != 0.08 else 0.05)
    # a target whose points pile up in one voxel at the gate keeps the k-d tree
    piled = TargetLevel(np.concatenate([pts, np.zeros((500, 3))]))
    d, _ = piled.nearest(q, 0.05)
    assert piled._grid is False
    assert np.array_equal(np.isfinite(d), np.isfinite(tree.query(q, distance_upper_bound=0.05)[0]))


def test_a_point_target_takes_its_normals_neighbourhoods_from_its_grid():
    """After a gated query the grid answers the k-nearest search of the normals (exact)."""
    from rangereg_ros.core.geometry import estimate_features
    rng = np.random.default_rng(12)
    pts = rng.uniform(-2, 2, (20000, 3)) * [1.0, 1.0, 0.005]
    pts = np.concatenate([pts, [[0.0, 0.0, 1.0]]])      # isolated: no neighbours in 3 gates
    level = TargetLevel(pts, k_neighbors=12)
    level.nearest(pts[:10], 0.05)
    nb = level._grid_neighbours()
    _, ref = cKDTree(pts).query(pts, k=12)
    assert np.array_equal(np.sort(nb, axis=1), np.sort(ref, axis=1))
    assert level._tree is not None                  # built for the isolated point only
    f, f_ref = level.features, estimate_features(pts, 12)
    assert np.allclose(np.abs(np.einsum('ij,ij->i', f.normals, f_ref.normals)), 1.0,
                       atol=1e-9)
    assert TargetLevel(pts)._grid_neighbours() is None     # no grid yet: the k-d tree


def test_knn_rows_is_exact_where_the_k_nearest_lie_beyond_the_neighbouring_voxels():
    """Sparse rows search up to three edges out, isolated ones go to the tree; all exact."""
    from rangereg_ros.core.voxel_hash import grid_of, knn_rows
    rng = np.random.default_rng(5)
    pts = np.concatenate([rng.uniform(-2, 2, (1000, 3)),          # dense: 27 voxels suffice
                          rng.uniform(-12, 12, (600, 3)),         # sparse: beyond one edge
                          [[40.0, 40.0, 40.0]]])                  # isolated: the tree's
    k = 10
    g = grid_of(pts, 1.0)
    near = g.knn(pts, k, g.edge)[1]
    far = g.knn(pts, k, 3.0 * g.edge)[1]
    assert (near[:, -1] < 0).sum() > 100 and (far[:, -1] < 0).sum() >= 1
    built = []
    idx = knn_rows(g, pts, k, lambda: built.append(1) or cKDTree(pts))
    _, ref = cKDTree(pts).query(pts, k=k)
    assert np.array_equal(np.sort(idx, axis=1), np.sort(ref, axis=1)) and built == [1]
