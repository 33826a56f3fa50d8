"""Closest points of every model type against brute force or the analytic answer."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rangereg_ros.core import models as M
from rangereg_ros.core.io import read_mesh

from conftest import DATA_DIR
MESH = DATA_DIR / 'stanford_bunny_scans' / 'reconstruction' / 'bun_zipper_res2.ply'


def _queries(rng, lo, hi, n_near, n_far, surface=None, noise=0.05):
    """Return queries near (samples of the model plus noise) and far (a box 3x the model's)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, ext = 0.5 * (lo + hi), np.maximum(hi - lo, 1e-3)
    far = c + (rng.random((n_far, lo.size)) - 0.5) * 3 * ext
    if surface is None:
        return far
    near = surface[rng.choice(len(surface), n_near)] + rng.normal(
        scale=noise * ext.max(), size=(n_near, lo.size))
    return np.vstack([near, far])


def _brute_triangles(mesh, q):
    a, b, c = mesh._abc
    best = np.empty(len(q))
    for k, x in enumerate(q):
        p, _ = M.closest_point_on_triangles(np.broadcast_to(x, a.shape), a, b, c)
        best[k] = np.linalg.norm(p - x, axis=1).min()
    return best


def _brute_segments(poly, q):
    a, d = poly._a, poly._d
    best = np.empty(len(q))
    for k, x in enumerate(q):
        p, _ = M.closest_point_on_segments(np.broadcast_to(x, a.shape), a, a + d)
        best[k] = np.linalg.norm(p - x, axis=1).min()
    return best


def _check_consistent(res, q):
    """Distances equal |q - p|, normals are unit (or zero), shapes as promised."""
    q3 = np.column_stack([q, np.zeros(len(q))]) if q.shape[1] == 2 else q
    assert res.points.shape == (len(q), 3) and res.normals.shape == (len(q), 3)
    assert res.distances.shape == (len(q),) and res.index.shape == (len(q),)
    np.testing.assert_allclose(res.distances, np.linalg.norm(q3 - res.points, axis=1),
                               atol=1e-12)
    nn = np.linalg.norm(res.normals, axis=1)
    assert np.all((np.abs(nn - 1) < 1e-9) | (nn == 0))


# -- primitives of the exact point-to-primitive distances -----------------------------------

def test_models_triangle_regions_match_dense_barycentric_search(rng):
    tri = rng.normal(size=(200, 3, 3))
    q = rng.normal(size=(200, 3)) * 2
    p, bary = M.closest_point_on_triangles(q, tri[:, 0], tri[:, 1], tri[:, 2])
    # dense barycentric grid of each triangle: nothing on it is closer than the answer
    s = np.linspace(0, 1, 81)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    grid = (tri[:, None, 0] + u[None, :, None] * (tri[:, None, 1] - tri[:, None, 0])
            + v[None, :, None] * (tri[:, None, 2] - tri[:, None, 0]))
    dense = np.linalg.norm(grid - q[:, None], axis=2).min(axis=1)
    d = np.linalg.norm(p - q, axis=1)
    assert np.all(d <= dense + 1e-12)
    assert np.all(dense - d < 0.05 * np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).max())
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(axis=1), 1)
    np.testing.assert_allclose(np.einsum('nk,nki->ni', bary, tri), p, atol=1e-12)
    # the residual of an interior answer is along the face normal (a true projection)
    inside = np.all(bary > 1e-6, axis=1)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    r = q - p
    assert np.allclose(np.linalg.norm(np.cross(r[inside], nrm[inside]), axis=1), 0, atol=1e-9)


def test_models_degenerate_triangle_falls_back_to_edges():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 0, 0]])
    c = np.array([[2.0, 0, 0]])        # collinear: zero area
    q = np.array([[1.5, 1.0, 0]])
    p, _ = M.closest_point_on_triangles(q, a, b, c)
    np.testing.assert_allclose(p, [[1.5, 0, 0]], atol=1e-12)


# -- discrete models ------------------------------------------------------------------------

def test_models_pointset_matches_brute_force_and_estimates_normals(rng):
    pts = rng.random((500, 3))
    pts[:, 2] = 0.1 * pts[:, 0]                    # a tilted plane: normals known
    ps = M.PointSet(pts)
    q = _queries(rng, pts.min(0), pts.max(0), 100, 100, pts)
    res = ps.closest_points(q)
    brute = np.linalg.norm(q[:, None] - pts[None], axis=2)
    np.testing.assert_allclose(res.distances, brute.min(axis=1), atol=1e-12)
    np.testing.assert_array_equal(res.index, brute.argmin(axis=1))
    _check_consistent(res, q)
    true_n = np.array([-0.1, 0, 1]) / np.linalg.norm([-0.1, 0, 1])
    assert np.all(np.abs(res.normals @ true_n) > 0.999)
    assert len(ps.sample_points(0.2)) < len(pts)


def test_models_pointset_2d_and_bad_input(rng):
    pts = rng.random((50, 2))
    ps = M.PointSet(pts)
    assert ps.dim == 2
    res = ps.closest_points(pts[:5])
    assert res.points.shape == (5, 3) and np.allclose(res.distances, 0)
    assert np.allclose(res.normals[:, 2], 0)
    with pytest.raises(ValueError, match=r'shape \(N, 3\) or \(N, 2\)'):
        M.PointSet(np.zeros((4, 4)))
    with pytest.raises(ValueError, match='NaN'):
        M.PointSet(np.array([[0, 0, np.nan]]))
    with pytest.raises(ValueError, match='query'):
        M.PointSet(rng.random((5, 3))).closest_points(np.zeros((3, 2)))


@pytest.mark.parametrize('dim', [2, 3])
def test_models_polyline_matches_brute_force(rng, dim):
    # a random walk with very uneven segment lengths plus a few long chords: pruning classes
    steps = rng.normal(size=(300, dim)) * rng.choice([0.01, 0.1, 1.0], size=(300, 1))
    verts = np.cumsum(steps, axis=0)
    poly = M.Polyline(verts)
    lo, hi = poly.bounds()
    q = _queries(rng, lo[:dim], hi[:dim], 300, 100, verts, noise=0.02)
    res = poly.closest_points(q)
    brute = _brute_segments(poly, q if dim == 3 else np.column_stack([q, np.zeros(len(q))]))
    np.testing.assert_allclose(res.distances, brute, rtol=0, atol=1e-12)
    _check_consistent(res, q)
    a, d = poly._a[res.index], poly._d[res.index]
    p_seg, _ = M.closest_point_on_segments(res.points, a, a + d)
    np.testing.assert_allclose(p_seg, res.points, atol=1e-12)   # the point lies on its segment
    if dim == 2:
        assert np.allclose(np.abs(np.einsum('ij,ij->i', res.normals[:, :2],
                                            d[:, :2])), 0, atol=1e-9)
    s = poly.sample_points(0.05)
    assert poly.closest_points(s).distances.max() < 1e-12


def test_models_polyline_segment_list_closed_polygon_normals():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    poly = M.Polyline(sq, closed=True)
    res = poly.closest_points(np.array([[0.5, -0.3], [1.4, 0.5], [0.5, 0.6], [2.0, 2.0]]))
    np.testing.assert_allclose(res.distances, [0.3, 0.4, 0.4, np.sqrt(2)], atol=1e-12)
    np.testing.assert_allclose(res.normals[:2], [[0, -1, 0], [1, 0, 0]], atol=1e-12)  # outward
    segs = M.Polyline.from_segments([[0, 0, 0], [5, 5, 5]], [[1, 0, 0], [5, 5, 6]])
    r = segs.closest_points(np.array([[0.5, 1.0, 0.0], [5, 5, 7.0]]))
    np.testing.assert_allclose(r.distances, [1.0, 1.0])
    np.testing.assert_array_equal(r.index, [0, 1])
    np.testing.assert_allclose(r.normals, [[0, 1, 0], [0, 0, 1]], atol=1e-12)
    with pytest.raises(ValueError, match='outside'):
        M.Polyline(sq, segments=[[0, 7]])


@pytest.fixture(scope='module')
def bunny_mesh():
    return read_mesh(MESH)


def test_models_mesh_matches_brute_force_on_bunny(bunny_mesh):
    rng = np.random.default_rng(3)
    mesh = bunny_mesh
    assert mesh.vertices.shape == (8171, 3) and mesh.faces.shape == (16301, 3)
    lo, hi = mesh.bounds()
    q = _queries(rng, lo, hi, 150, 50, mesh.vertices, noise=0.02)
    res = mesh.closest_points(q)
    np.testing.assert_allclose(res.distances, _brute_triangles(mesh, q), rtol=0, atol=1e-13)
    _check_consistent(res, q)
    # the answer lies in the triangle it names, and interior answers are true projections
    bary = mesh.barycentric(res.points, res.index)
    assert np.all(bary >= -1e-9)
    inside = np.all(bary > 1e-6, axis=1) & (res.distances > 1e-9)
    r = (q - res.points)[inside] / res.distances[inside, None]
    assert np.allclose(np.abs(np.einsum('ij,ij->i', r, res.normals[inside])), 1, atol=1e-6)


def test_models_mesh_normals_area_and_sampling():
    # unit cube, outward winding: face normals, vertex normals, area, uniform sampling
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    mesh = M.TriangleMesh(v, f)
    assert abs(mesh.area - 6.0) < 1e-12
    centre_out = np.einsum('ij,ij->i', mesh.face_normals, mesh.centroids - 0.5)
    assert np.all(centre_out > 0)
    vn = mesh.vertex_normals
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1, atol=1e-12)
    assert np.all(np.einsum('ij,ij->i', vn, v - 0.5) > 0.5)          # outward at every corner
    # vertex 0 is in two triangles of each of its faces; vertex 1 in one of x=0 and y=0 and
    # two of z=1 ... area weighting: the sum of its triangles' area-scaled normals
    np.testing.assert_allclose(vn[0], -np.ones(3) / np.sqrt(3), atol=1e-12)
    tris = np.flatnonzero(np.any(f == 1, axis=1))
    acc = (mesh.face_normals[tris] * mesh.areas[tris, None]).sum(axis=0)
    np.testing.assert_allclose(vn[1], acc / np.linalg.norm(acc), atol=1e-12)
    pts, nrm = mesh.sample_points(0.05, return_normals=True)
    assert abs(len(pts) - 6 / 0.05 ** 2) <= 1
    assert mesh.closest_points(pts).distances.max() < 1e-12
    # area-weighted: each face of the cube gets about a sixth of the samples
    counts = np.array([np.sum(np.abs(nrm @ ax) > 0.5) for ax in np.eye(3)])
    assert np.all(np.abs(counts / len(pts) - 1 / 3) < 0.03)
    res = mesh.closest_points(np.array([[0.5, 0.5, 2.0], [2.0, 2.0, 2.0], [0.5, 0.5, 0.4]]))
    np.testing.assert_allclose(res.distances, [1.0, np.sqrt(3), 0.4], atol=1e-12)
    np.testing.assert_allclose(res.normals[0], [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError, match='faces'):
        M.TriangleMesh(v, [[0, 1, 99]])


# -- implicit models ------------------------------------------------------------------------

def _generic(model_exact):
    """Build the same implicit surface without its closed form: Newton from the seeds."""
    m = model_exact
    return type(m)(m.f, m.grad, (m._lo, m._hi), hessian=m.hessian, sampler=m._sampler,
                   name=m.name + '_generic')


@pytest.mark.parametrize('name,params', [
    ('sphere', dict(center=(0.1, -0.2, 0.3), radius=0.7)),
    ('cylinder', dict(center=(0, 0, 0.5), axis=(1, 1, 0), radius=0.4, height=2.0)),
    ('torus', dict(center=(0.2, 0, 0), axis=(0, 1, 1), major_radius=1.0, minor_radius=0.3)),
    ('plane', dict(point=(0, 0, 1), normal=(1, 2, 3), size=2.0)),
])
def test_models_implicit_newton_matches_analytic_answer(rng, name, params):
    exact = M.primitive(name, **params)
    generic = _generic(exact)
    lo, hi = exact.bounds()
    seeds = exact.seeds()
    q = _queries(rng, lo, hi, 200, 100, seeds, noise=0.1)
    if name == 'cylinder':       # stay within the sampled length of the infinite cylinder
        a = np.array([1, 1, 0]) / np.sqrt(2)
        ax = (q - [0, 0, 0.5]) @ a
        q += np.outer(np.clip(ax, -0.8, 0.8) - ax, a)
    ra, rg = exact.closest_points(q), generic.closest_points(q)
    np.testing.assert_allclose(rg.distances, ra.distances, rtol=0, atol=1e-10)
    np.testing.assert_allclose(rg.points, ra.points, rtol=0, atol=1e-9)
    assert np.all(np.abs(np.einsum('ij,ij->i', rg.normals, ra.normals)) > 1 - 1e-9)
    _check_consistent(ra, q)
    _check_consistent(rg, q)
    np.testing.assert_allclose(exact.value(ra.points), 0, atol=1e-12)
    if name == 'sphere':
        d_true = np.abs(np.linalg.norm(q - params['center'], axis=1) - params['radius'])
        np.testing.assert_allclose(ra.distances, d_true, atol=1e-13)
    assert np.all(ra.index == -1)


@pytest.mark.parametrize('name,params', [
    ('ellipsoid', dict(center=(0, 0.1, 0), radii=(1.0, 0.6, 0.3), rotvec=(0.3, -0.2, 0.5))),
    ('superquadric', dict(radii=(1.0, 0.8, 0.6), e1=0.5, e2=0.7, rotvec=(0, 0.4, 0))),
    ('superquadric', dict(radii=(0.5, 0.5, 0.8), e1=1.6, e2=1.2)),
])
def test_models_implicit_without_closed_form_vs_dense_sampling(rng, name, params):
    model = M.primitive(name, **params)
    lo, hi = model.bounds()
    q = _queries(rng, lo, hi, 150, 60, model.seeds(), noise=0.1)
    res = model.closest_points(q)
    _check_consistent(res, q)
    # on the zero set, and a stationary point of the distance (q - p parallel to grad f)
    np.testing.assert_allclose(model.value(res.points), 0, atol=1e-11)
    g = model.grad(res.points)
    r = q - res.points
    sine = np.linalg.norm(np.cross(r, g), axis=1) / np.linalg.norm(g, axis=1)
    smooth = np.ones(len(q), dtype=bool)
    if max(params.get('e1', 1), params.get('e2', 1)) > 1:
        # exponents above 1 give creases along the local axes planes, where f is not C2 and
        # the closest point may sit on the crease itself (not a smooth stationary point)
        smooth = ~np.any(np.abs(res.points) < 1e-9, axis=1)
        assert smooth.mean() > 0.9
    assert np.all(sine[smooth] <= 1e-9 + 1e-9 * res.distances[smooth])
    # never farther than a dense sampling of the surface, and close to it
    dense = model._zero_set_samples(0.01)
    brute = cKDTree(dense).query(q)[0]
    assert np.all(res.distances <= brute + 1e-12)
    assert np.all(brute - res.distances < 0.02)


def test_models_implicit_from_user_functions_uses_grid_sampling(rng):
    # a user-written implicit surface (no sampler): a "peanut" of two overlapping spheres
    c1, c2, r = np.array([-0.3, 0, 0]), np.array([0.3, 0, 0]), 0.5

    def f(x):
        return np.minimum(np.linalg.norm(x - c1, axis=1), np.linalg.norm(x - c2, axis=1)) - r

    def grad(x):
        d1, d2 = x - c1, x - c2
        n1, n2 = np.linalg.norm(d1, axis=1), np.linalg.norm(d2, axis=1)
        return np.where((n1 < n2)[:, None], d1 / n1[:, None], d2 / n2[:, None])

    model = M.ImplicitSurface(f, grad, ((-0.9, -0.6, -0.6), (0.9, 0.6, 0.6)), seed_spacing=0.04)
    q = rng.normal(size=(200, 3)) * 0.6
    res = model.closest_points(q)
    d_true = np.minimum(np.abs(np.linalg.norm(q - c1, axis=1) - r),
                        np.abs(np.linalg.norm(q - c2, axis=1) - r))
    # exact answer: the nearer sphere, unless that point is inside the other sphere
    p1 = c1 + r * (q - c1) / np.linalg.norm(q - c1, axis=1)[:, None]
    p2 = c2 + r * (q - c2) / np.linalg.norm(q - c2, axis=1)[:, None]
    ok1 = np.linalg.norm(p1 - c2, axis=1) >= r
    ok2 = np.linalg.norm(p2 - c1, axis=1) >= r
    cand = np.where(ok1, np.linalg.norm(q - p1, axis=1), np.inf)
    cand = np.minimum(cand, np.where(ok2, np.linalg.norm(q - p2, axis=1), np.inf))
    clean = np.isfinite(cand) & (np.abs(cand - d_true) < 1e-12)
    assert clean.sum() > 100
    np.testing.assert_allclose(res.distances[clean], cand[clean], atol=1e-9)
    assert len(model.sample_points(0.05)) > 100


@pytest.mark.parametrize('form', ['implicit', 'parametric'])
def test_models_curves_2d_circle_and_ellipse(rng, form):
    circle = M.primitive('circle', form=form, center=(0.5, -0.5), radius=0.8)
    q = rng.normal(size=(300, 2))
    res = circle.closest_points(q)
    d_true = np.abs(np.linalg.norm(q - [0.5, -0.5], axis=1) - 0.8)
    np.testing.assert_allclose(res.distances, d_true, atol=1e-12)
    radial = (res.points[:, :2] - [0.5, -0.5]) / 0.8
    np.testing.assert_allclose(res.normals[:, :2], radial, atol=1e-9)     # outward
    assert np.allclose(res.points[:, 2], 0) and circle.dim == 2
    # a 3D query off the plane: z adds to the distance in quadrature
    q3 = np.column_stack([q, np.full(len(q), 0.3)])
    np.testing.assert_allclose(circle.closest_points(q3).distances,
                               np.hypot(d_true, 0.3), atol=1e-12)
    ell = M.primitive('ellipse', form=form, center=(0, 0), radii=(1.0, 0.4), angle=0.3)
    r2 = ell.closest_points(q)
    dense = ell.sample_points(0.0005)[:, :2] if form == 'parametric' else \
        M.ParametricCurve.ellipse((0, 0), (1.0, 0.4), 0.3).grid_samples(0.0005)
    brute = cKDTree(dense).query(q)[0]
    assert np.all(r2.distances <= brute + 1e-12) and np.all(brute - r2.distances < 1e-4)


def test_models_parametric_surfaces_match_analytic(rng):
    sphere = M.primitive('sphere', form='parametric', center=(0, 0, 0.2), radius=0.5)
    q = np.vstack([rng.normal(size=(300, 3)), [[0, 0, 1.5], [0, 0, -0.9], [1e-7, 0, 0.8]]])
    res = sphere.closest_points(q)
    d_true = np.abs(np.linalg.norm(q - [0, 0, 0.2], axis=1) - 0.5)
    np.testing.assert_allclose(res.distances, d_true, atol=1e-11)
    radial = (res.points - [0, 0, 0.2]) / 0.5
    assert np.all(np.einsum('ij,ij->i', res.normals, radial) > 1 - 1e-6)   # poles included
    assert res.params.shape == (len(q), 2)
    np.testing.assert_allclose(sphere.evaluate(res.params), res.points, atol=1e-15)
    torus = M.primitive('torus', form='parametric', major_radius=1.0, minor_radius=0.25)
    qt = rng.normal(size=(300, 3))
    qt = qt[np.linalg.norm(qt[:, :2], axis=1) > 1e-3]
    rho = np.linalg.norm(qt[:, :2], axis=1)
    d_true = np.abs(np.hypot(rho - 1.0, qt[:, 2]) - 0.25)
    np.testing.assert_allclose(torus.closest_points(qt).distances, d_true, atol=1e-11)


def test_models_parametric_bounded_domain_clamps_to_edges(rng):
    # a finite cylinder patch: beyond its ends the answer lies on the end circles
    cyl = M.primitive('cylinder', form='parametric', radius=0.5, height=1.0)
    q = np.column_stack([rng.normal(size=(200, 2)), rng.uniform(-2, 2, 200)])
    res = cyl.closest_points(q)
    rho = np.linalg.norm(q[:, :2], axis=1)
    dz = np.maximum(np.abs(q[:, 2]) - 0.5, 0)
    np.testing.assert_allclose(res.distances, np.hypot(rho - 0.5, dz), atol=1e-11)
    plane = M.ParametricSurface.plane(point=(0, 0, 0), normal=(0, 0, 1), size=2.0)
    qp = rng.uniform(-3, 3, size=(200, 3))
    box = np.clip(qp[:, :2], -1, 1)
    d_true = np.linalg.norm(qp - np.column_stack([box, np.zeros(200)]), axis=1)
    np.testing.assert_allclose(plane.closest_points(qp).distances, d_true, atol=1e-12)


def test_models_parametric_user_surface_vs_dense_grid(rng):
    # a saddle patch z = a (u^2 - v^2), u, v in [-1, 1], finite-difference second derivatives
    a = 0.4
    surf = M.ParametricSurface(
        lambda u, v: np.stack([u, v, a * (u * u - v * v)], 1),
        lambda u, v: (np.stack([np.ones_like(u), np.zeros_like(u), 2 * a * u], 1),
                      np.stack([np.zeros_like(u), np.ones_like(u), -2 * a * v], 1)),
        ((-1, 1), (-1, 1)), grid=(64, 64))
    q = rng.uniform(-1.5, 1.5, size=(300, 3))
    res = surf.closest_points(q)
    s = np.linspace(-1, 1, 801)
    uu, vv = np.meshgrid(s, s)
    dense = np.stack([uu.ravel(), vv.ravel(), a * (uu.ravel() ** 2 - vv.ravel() ** 2)], 1)
    brute = cKDTree(dense).query(q)[0]
    assert np.all(res.distances <= brute + 1e-12) and np.all(brute - res.distances < 2e-3)
    _check_consistent(res, q)


def test_models_parametric_curve_3d_helix(rng):
    helix = M.primitive('helix', radius=0.5, pitch=0.3, turns=3)
    q = rng.uniform(-1, 1, size=(300, 3)) + [0, 0, 0.45]
    res = helix.closest_points(q)
    dense = helix.evaluate(np.linspace(0, 6 * np.pi, 200001)[:, None])
    brute = cKDTree(dense).query(q)[0]
    assert np.all(res.distances <= brute + 1e-12) and np.all(brute - res.distances < 1e-5)
    to_q = (q - res.points) / res.distances[:, None]
    np.testing.assert_allclose(res.normals, to_q, atol=1e-12)
    on = helix.closest_points(dense[::1000])
    assert on.distances.max() < 1e-9 and np.allclose(on.normals, 0)


# -- factory, spec strings, sampling --------------------------------------------------------

def test_models_primitive_spec_strings():
    m = M.parse_primitive_spec('sphere:radius=0.5,center=0;0;1')
    assert isinstance(m, M.ImplicitSurface)
    np.testing.assert_allclose(m.closest_points(np.array([[0, 0, 3.0]])).points, [[0, 0, 1.5]])
    t = M.parse_primitive_spec('torus:major_radius=1,minor_radius=0.2,axis=0;0;1,form=parametric')
    assert isinstance(t, M.ParametricSurface)
    assert M.is_primitive_spec('superquadric:e1=0.3') and not M.is_primitive_spec('scan.ply')
    assert M.is_primitive_spec('plane') and isinstance(M.parse_primitive_spec('plane'),
                                                       M.ImplicitSurface)
    for spec, msg in [('cube:size=1', 'unknown primitive'), ('sphere:radius', 'key=value'),
                      ('sphere:radius=abc', 'expected numbers'),
                      ('sphere:colour=1', 'no parameter'), ('sphere:radius=-1', 'positive'),
                      ('superquadric:form=parametric', 'no \'parametric\' form'),
                      ('sphere:radius=1;2', 'one number'),
                      ('torus:major_radius=1,minor_radius=2', 'ring torus')]:
        with pytest.raises(ValueError, match=msg):
            M.parse_primitive_spec(spec)


@pytest.mark.parametrize('name', ['plane', 'sphere', 'cylinder', 'torus', 'ellipsoid',
                                  'superquadric', 'circle', 'ellipse', 'helix'])
def test_models_sample_points_lie_on_model_with_spacing(name):
    model = M.primitive(name)
    pts = model.sample_points(0.05)
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 20
    assert model.closest_points(pts if model.dim == 3 else pts[:, :2]).distances.max() < 1e-9
    nn = cKDTree(pts).query(pts, k=2)[0][:, 1]
    assert np.median(nn) > 0.5 * 0.05 * (0.5 if model.dim == 3 else 1)
    assert np.median(nn) < 2.5 * 0.05
    lo, hi = model.bounds()
    assert np.all(pts >= lo - 0.06) and np.all(pts <= hi + 0.06)
