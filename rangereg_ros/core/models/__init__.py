"""
Registration targets: every geometric data type of Besl & McKay 1992 with exact closest points.

Besl & McKay, "A Method for Registration of 3-D Shapes", PAMI 14(2), 1992, Sec. III lists the
representations a model shape may take: point sets, line segment sets (polylines), triangle
sets (meshes), implicit curves and surfaces ``g(r) = 0`` and parametric curves and surfaces
``r(u)``, ``r(u, v)``; Sec. III.A-G give the point-to-shape distance for each. Every class here
answers the same vectorised query ``closest_points(query)`` exactly:

- ``PointSet``: a k-d tree (Sec. III.A, Eq. 2).
- ``Polyline`` and ``TriangleMesh``: exact point-segment (Sec. III.B, Eq. 3) and point-triangle
  distances (Sec. III.C, Eq. 4; regions as in Ericson, "Real-Time Collision Detection" 2005,
  Sec. 5.1.5) with candidate pruning that stays exact: primitives are indexed by their
  bounding spheres (centre, radius rho) in radius classes, and a class is searched until its
  next candidate's centre is farther than ``best + rho_max``, so no primitive that could be
  closer is skipped.
- Implicit models (Sec. III.F): Newton's method on the Lagrange conditions
  ``x - q + lambda grad f(x) = 0, f(x) = 0`` from the nearest point of a dense sampling of the
  zero set, with step halving; the result is verified to be no farther than that sample.
- Parametric models (Sec. III.D-E): Newton's method on ``(u, v)`` minimising
  ``|x(u, v) - q|^2`` from the best point of a sampled grid, with an active set at the bounds
  of a bounded domain and wrapping of periodic parameters.

Built-in analytic primitives (plane, sphere, cylinder, torus, ellipsoid, superquadric and the
2D circle and ellipse, the 3D helix) come from :func:`primitive` or a spec string
``'sphere:radius=0.5,center=0;0;0'`` (:func:`parse_primitive_spec`).

One module per family, all re-exported here: :mod:`.base` (``Model``, ``ClosestPoints``, the
shared helpers), :mod:`.points`, :mod:`.polyline`, :mod:`.mesh` (with the bounding-sphere
search of :mod:`.index`), :mod:`.parametric`, :mod:`.implicit` (whose primitives sample their
zero sets with the parametric forms) and :mod:`.primitives` (the factory and spec strings).
"""

from .base import ClosestPoints, Model
from .implicit import ImplicitCurve, ImplicitSurface
from .mesh import closest_point_on_triangles, TriangleMesh
from .parametric import ParametricCurve, ParametricSurface
from .points import PointSet
from .polyline import closest_point_on_segments, Polyline
from .primitives import is_primitive_spec, parse_primitive_spec, primitive, PRIMITIVES

__all__ = [
    'ClosestPoints', 'Model', 'PointSet', 'Polyline', 'TriangleMesh', 'ImplicitCurve',
    'ImplicitSurface', 'ParametricCurve', 'ParametricSurface', 'primitive',
    'parse_primitive_spec', 'is_primitive_spec', 'PRIMITIVES',
    'closest_point_on_segments', 'closest_point_on_triangles',
]
