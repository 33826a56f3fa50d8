"""The compiled feature and voxel-key kernels against numpy and LAPACK (the references)."""

from __future__ import annotations

from conftest import DATA_DIR
import numpy as np
import pytest
from rangereg_ros.core.geometry import estimate_features, range_filter, symmetric_eig3
from rangereg_ros.core.io import read_cloud
from rangereg_ros.core.voxel import _sorted_groups as voxel_groups
from rangereg_ros.core.voxel import first_per_voxel, voxel_downsample, voxel_keys
from scipy.spatial import cKDTree


def _covariances(rng, n):
    """Neighbourhood-like covariances: planes, lines, blobs, plus exact degenerate cases."""
    shapes = np.array([[1, 0.5, 0.01], [1, 1e-3, 1e-3], [1, 1, 1]])   # plane, line, blob
    x = rng.normal(size=(n, 10, 3)) * shapes[rng.integers(0, 3, n)][:, None, :]
    d = x - x.mean(axis=1, keepdims=True)
    a = np.matmul(d.transpose(0, 2, 1), d) / 10
    special = [np.eye(3), np.diag([1.0, 1.0, 2.0]), np.diag([2.0, 1.0, 1.0]), np.zeros((3, 3))]
    return np.concatenate([a, np.stack(special)])


def test_symmetric_eig3_matches_lapack():
    a = _covariances(np.random.default_rng(1), 5000)
    w, v = symmetric_eig3(a)
    w_ref, v_ref = np.linalg.eigh(a)
    scale = np.abs(w_ref).max(axis=1, keepdims=True) + 1e-300
    # the trigonometric cubic solution is accurate to about 1e-11 of the largest eigenvalue
    # (measured worst case 2.3e-11, on nearly repeated small eigenvalues of line-like points)
    assert np.all(np.abs(w - w_ref) <= 1e-9 * scale)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    # a unit vector with A v = lambda_min v (the sign and, where repeated, the choice are free)
    resid = np.einsum('nij,nj->ni', a, v) - w_ref[:, :1] * v
    assert np.all(np.linalg.norm(resid, axis=1) <= 1e-8 * scale[:, 0])
    unique = (w_ref[:, 1] - w_ref[:, 0]) > 1e-6 * scale[:, 0]
    assert unique.sum() > 3000
    assert np.allclose(np.abs(np.einsum('ij,ij->i', v, v_ref[:, :, 0]))[unique], 1.0, atol=1e-9)


@pytest.mark.parametrize('k', [3, 10])
def test_estimate_features_match_the_gathered_numpy_pca(k):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-5, 5, (3000, 3)) * [1.0, 1.0, 0.05]
    f = estimate_features(pts, k, viewpoint=np.array([0.0, 0.0, 10.0]))
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.matmul(d.transpose(0, 2, 1), d) / k
    w, v = np.linalg.eigh(cov)
    toward = np.einsum('ij,ij->i', v[:, :, 0], [0.0, 0.0, 10.0] - pts)
    n_ref = v[:, :, 0] * np.sign(toward)[:, None]
    assert np.allclose(f.covariances, cov, atol=1e-12)
    assert np.allclose(f.eigenvalues, np.clip(w, 0, None), atol=1e-10)
    assert np.allclose(f.normals, n_ref, atol=1e-8)
    assert np.allclose(f.curvature, np.clip(w, 0, None)[:, 0] / w.sum(axis=1), atol=1e-10)


def _sorted_groups(keys):
    """Numpy reference: the rows of each voxel, by sorting the keys."""
    order = np.argsort(keys, kind='stable')
    ks = keys[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    return np.split(order, starts[1:])


@pytest.mark.parametrize('edge', [0.05, 0.3, 2.0])
def test_voxel_keys_and_downsampling_match_the_reference(edge):
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.uniform(-3, 3, (4000, 3)), rng.normal(0, 0.2, (2000, 3)),
                          [[1e7, -1e7, 0.0]]])                     # beyond the key range
    keys = voxel_keys(pts, edge)
    groups = _sorted_groups(keys)
    ijk = np.clip(np.floor(pts / edge).astype(np.int64), -(1 << 20), (1 << 20) - 1)
    assert len(np.unique(keys)) == len(np.unique(ijk, axis=0)) == len(groups)
    first = first_per_voxel(pts, edge)
    assert np.all(np.diff(first) > 0) and np.array_equal(np.sort(keys[first]), np.unique(keys))
    chosen = voxel_downsample(pts, edge)
    assert np.all(np.diff(chosen) > 0) and len(chosen) == len(groups)
    by_key = {int(keys[g[0]]): g for g in groups}
    for r in chosen:                  # a point nearest its voxel's centroid (ties: any)
        g = by_key.pop(int(keys[r]))
        d = np.linalg.norm(pts[g] - pts[g].mean(axis=0), axis=1)
        assert np.linalg.norm(pts[r] - pts[g].mean(axis=0)) <= d.min() + 1e-12
    assert not by_key                 # one point in every voxel
    # planar points are voxelised as points at z = 0
    flat = pts[:, :2].copy()
    assert np.array_equal(voxel_downsample(flat, edge),
                          voxel_downsample(np.column_stack([flat, np.zeros(len(flat))]), edge))


def _downsample_numpy(points, edge):
    """Pick as the numpy passes the compiled voxel_downsample replaced (first nearest)."""
    n = points.shape[0]
    order, starts = voxel_groups(points, edge)
    counts = np.diff(np.r_[starts, n])
    sp = points[order]
    diff = sp - np.repeat(np.add.reduceat(sp, starts, axis=0) / counts[:, None], counts, axis=0)
    d2 = np.einsum('ij,ij->i', diff, diff)
    hit = np.flatnonzero(d2 <= np.repeat(np.minimum.reduceat(d2, starts), counts))
    first = hit[np.r_[True, np.searchsorted(starts, hit[1:], 'right')
                      != np.searchsorted(starts, hit[:-1], 'right')]]
    return np.sort(order[first])


@pytest.mark.parametrize('edge', [0.001, 0.002, 0.004])
def test_downsampling_picks_as_the_numpy_passes_on_quantised_real_scans(edge):
    # the Stanford scans' coordinates are quantised: many points tie for nearest to a
    # centroid, and the rounding of the centroid decides which is kept (a different pick
    # moved the bunny bench's 30/45-degree success rates by 0.02-0.04)
    pts = read_cloud(DATA_DIR / 'stanford_bunny_scans' / 'bun000.ply').points
    assert np.array_equal(voxel_downsample(pts, edge), _downsample_numpy(pts, edge))


@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_range_filter_matches_the_numpy_filter(dtype):
    rng = np.random.default_rng(6)
    pts = rng.uniform(-30, 30, (5000, 3)).astype(dtype)
    pts[::97, 1] = np.nan
    pts[::131, 2] = np.inf
    times = rng.uniform(0.0, 0.1, 5000)
    times[::211] = np.nan
    out, t, bad = range_filter(pts, times, 2.0, 25.0)
    p64 = pts.astype(np.float64)
    finite = np.isfinite(p64).all(axis=1) & np.isfinite(times)
    with np.errstate(invalid='ignore'):
        r2 = np.einsum('ij,ij->i', p64, p64)
    keep = finite & (r2 >= 4.0) & (r2 <= 625.0)
    assert out.dtype == np.float64 and np.array_equal(out, p64[keep])
    assert np.array_equal(t, times[keep]) and bad == int((~finite).sum())
    out, t, bad = range_filter(pts, None, 0.0, 1e9)
    assert t is None and np.array_equal(out, p64[np.isfinite(p64).all(axis=1)])
