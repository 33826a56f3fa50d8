"""Every model type of Besl and McKay (1992) serves as a registration target."""

import numpy as np
import pytest

from conftest import assert_transform_close, pose
from rangereg_ros.core import load_config, Registration
from rangereg_ros.core.geometry import invert, transform_points
from rangereg_ros.core.models import (ImplicitCurve, ImplicitSurface, ParametricCurve,
                                      ParametricSurface, Polyline, TriangleMesh)

T_3D = pose(0.02, -0.015, 0.01, roll=0.02, pitch=-0.015, yaw=0.03)
T_2D = pose(0.03, -0.02, 0.0, yaw=0.04)


def _box_mesh():
    """Build a 1.0 x 0.6 x 0.3 box with a 0.2 m ridge on top (no symmetry left)."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, .6, 0], [0, .6, 0],
                  [0, 0, .3], [1, 0, .3], [1, .6, .3], [0, .6, .3], [.3, .3, .5]], float)
    f = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                  [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
                  [4, 5, 8], [5, 6, 8], [6, 7, 8], [7, 4, 8]])
    return TriangleMesh(v, f)


def _room_polyline():
    """Build a 2-D room outline with a pillar from closed polyline segments."""
    outer = [(-3, -2), (3, -2), (3, 2), (1, 2), (1, 2.5), (-3, 2.5)]
    pillar = [(0.5, -0.5), (1.2, -0.5), (1.2, 0.3), (0.5, 0.3)]
    starts, ends = [], []
    for poly in (outer, pillar):
        for a, b in zip(poly, poly[1:] + poly[:1]):
            starts.append(a)
            ends.append(b)
    return Polyline.from_segments(np.array(starts, float), np.array(ends, float))


CASES = {
    'triangle_mesh': (_box_mesh, T_3D, 'default', 0.01),
    'implicit_surface_ellipsoid': (lambda: ImplicitSurface.ellipsoid(radii=(1.0, 0.7, 0.5)),
                                   T_3D, 'default', 0.02),
    'implicit_surface_superquadric': (
        lambda: ImplicitSurface.superquadric(radii=(1.0, 0.6, 0.4), e1=0.6, e2=0.8),
        T_3D, 'default', 0.02),
    'parametric_surface_ellipsoid': (
        lambda: ParametricSurface.ellipsoid(radii=(1.0, 0.7, 0.5)), T_3D, 'default', 0.02),
    'polyline_2d': (_room_polyline, T_2D, 'planar_2d', 0.03),
    'implicit_curve_ellipse': (lambda: ImplicitCurve.ellipse(radii=(1.0, 0.5)), T_2D,
                               'planar_2d', 0.01),
    'parametric_curve_ellipse': (lambda: ParametricCurve.ellipse(radii=(1.0, 0.5)), T_2D,
                                 'planar_2d', 0.01),
}


@pytest.mark.parametrize('name', sorted(CASES))
def test_model_is_a_registration_target(name):
    make, T_gt, preset, spacing = CASES[name]
    model = make()
    rng = np.random.default_rng(0)
    target_pts = model.sample_points(spacing)
    # the scan: model samples seen from the source frame, p_source = T_gt^-1 p_target
    source = transform_points(invert(T_gt), target_pts[::2])
    if model.dim == 2:
        source[:, 2] = 0.0
    source += 0.001 * rng.normal(size=source.shape) * ([1, 1, 0] if model.dim == 2 else 1)
    overrides = {'rejection.max_distance.max_distance': 0.2}
    res = Registration(load_config(preset, overrides)).register(source, model, np.eye(4))
    assert_transform_close(res.T_target_source, T_gt, 0.005, 0.3)
    # pairs are exact closest points on the model: residuals at the noise level
    assert res.rmse < 0.005
