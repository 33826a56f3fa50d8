"""
Parametric curves ``x(u)`` and surfaces ``x(u, v)`` (Besl & McKay 1992, Sec. III.D-E).

Closest points by Newton's method on the parameters minimising ``|x(u, v) - q|^2`` from the
best point of a sampled grid, with an active set at the bounds of a bounded domain and
wrapping of periodic parameters.
"""

from __future__ import annotations

from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..voxel import voxel_downsample
from .base import (_dot, _frame_from_axis, _pad3, _positive, _radii, _rotation, _rotation_2d,
                   _towards, _unit, _vec, Array, ClosestPoints, Model)


def _wrap(u: Array, lo: Array, hi: Array, periodic: Array) -> Array:
    """Wrap periodic parameters into [lo, hi) and clamp the others to [lo, hi]."""
    span = hi - lo
    wrapped = lo + np.mod(u - lo, span)
    return np.where(periodic, wrapped, np.clip(u, lo, hi))


class _ParametricModel(Model):
    """Common machinery of ParametricCurve (p = 1) and ParametricSurface (p = 2)."""

    nparams = 1

    def __init__(self, x: Callable, dx: Callable, domain, periodic, d2x: Optional[Callable],
                 dim: int, grid: Optional[Sequence[int]], name: str) -> None:
        p = self.nparams
        dom = np.asarray(domain, dtype=np.float64).reshape(p, 2)
        if not np.all(np.isfinite(dom)) or np.any(dom[:, 1] <= dom[:, 0]):
            raise ValueError(f'{name}: domain must be finite (lo, hi) pairs with lo < hi, '
                             f'got {domain!r}')
        if dim not in (2, 3):
            raise ValueError(f'{name}: dim must be 2 or 3, got {dim}')
        self.dim = dim
        self._x, self._dx, self._d2x = x, dx, d2x
        self.lo, self.hi = dom[:, 0], dom[:, 1]
        self.periodic = np.broadcast_to(np.asarray(periodic, dtype=bool), (p,)).copy()
        self.name = name
        self.grid = tuple(int(g) for g in grid) if grid is not None else (
            (4096,) if p == 1 else (256, 256))
        self._seed_u: Optional[Array] = None
        self._seed_tree: Optional[cKDTree] = None
        extent = np.ptp(self._grid_points([64] * p)[1], axis=0)
        self.scale = max(float(np.linalg.norm(extent)), 1e-12)

    # evaluation ------------------------------------------------------------------------
    def evaluate(self, u: Array) -> Array:
        """Points x(u) for parameters (N, p); returns (N, dim)."""
        return np.asarray(self._x(*self._split(np.asarray(u, dtype=np.float64))))

    def _split(self, u: Array):
        return [u[:, k] for k in range(self.nparams)]

    def _derivs(self, u: Array) -> List[Array]:
        out = self._dx(*self._split(u))
        return [np.asarray(out)] if self.nparams == 1 else [np.asarray(o) for o in out]

    def _second(self, u: Array) -> List[Array]:
        """Second derivatives: curve [x_uu]; surface [x_uu, x_uv, x_vv]."""
        if self._d2x is not None:
            out = self._d2x(*self._split(u))
            return [np.asarray(out)] if self.nparams == 1 else [np.asarray(o) for o in out]
        h = 1e-5 * (self.hi - self.lo)
        res = []
        for k in range(self.nparams):
            e = np.zeros(self.nparams)
            e[k] = h[k]
            dp, dm = self._derivs(u + e), self._derivs(u - e)
            res.append([(a - b) / (2 * h[k]) for a, b in zip(dp, dm)])
        if self.nparams == 1:
            return [res[0][0]]
        return [res[0][0], 0.5 * (res[0][1] + res[1][0]), res[1][1]]

    def _grid_params(self, counts: Sequence[int]) -> Array:
        axes = []
        for k, m in enumerate(counts):
            m = max(2, int(m))
            axes.append(np.linspace(self.lo[k], self.hi[k], m, endpoint=not self.periodic[k]))
        mesh = np.meshgrid(*axes, indexing='ij')
        return np.stack([g.reshape(-1) for g in mesh], axis=1)

    def _grid_points(self, counts):
        u = self._grid_params(counts)
        return u, self.evaluate(u)

    def grid_samples(self, spacing: float) -> Array:
        """Points on the model about ``spacing`` apart (grid in parameters, voxel-thinned)."""
        s = self._check_spacing(spacing)
        u, x = self._grid_points([64] * self.nparams)
        counts = []
        shape = [64] * self.nparams
        xs = x.reshape(shape + [self.dim])
        for k in range(self.nparams):
            steps = np.linalg.norm(np.diff(xs, axis=k), axis=-1)
            counts.append(int(np.clip(np.ceil(steps.sum(axis=k).max() / s * 2), 4, 20000)))
        total = int(np.prod(counts))
        if total > 8_000_000:
            raise ValueError(f'{self.name}: spacing {s:g} needs {total} grid samples; '
                             'use a larger spacing')
        _, x = self._grid_points(counts)
        return x[voxel_downsample(_pad3(x), s)]

    # closest point ---------------------------------------------------------------------
    def _seeds(self):
        if self._seed_u is None:
            self._seed_u, pts = self._grid_points(self.grid)
            self._seed_tree = cKDTree(pts)
        return self._seed_u

    def _newton(self, q: Array, u: Array, max_iter: int = 60) -> Array:
        """Newton on the parameters minimising |x(u) - q|^2 / 2, with bounds (B&M III.D-E)."""
        p = self.nparams
        lo, hi, per = self.lo, self.hi, self.periodic
        tol = 1e-14 * (hi - lo)
        act = np.arange(q.shape[0])
        for _ in range(max_iter):
            if act.size == 0:
                break
            ua, qa = u[act], q[act]
            x = self.evaluate(ua)
            r = x - qa
            D = self._derivs(ua)
            S = self._second(ua)
            g = np.stack([_dot(r, Dk) for Dk in D], axis=1)
            if p == 1:
                H = (_dot(D[0], D[0]) + _dot(r, S[0]))[:, None, None]
                G = _dot(D[0], D[0])[:, None, None]
            else:
                huv = _dot(D[0], D[1])
                h01 = huv + _dot(r, S[1])
                H = np.stack([np.stack([_dot(D[0], D[0]) + _dot(r, S[0]), h01], 1),
                              np.stack([h01, _dot(D[1], D[1]) + _dot(r, S[2])], 1)], axis=1)
                G = np.stack([np.stack([_dot(D[0], D[0]), huv], 1),
                              np.stack([huv, _dot(D[1], D[1])], 1)], axis=1)
            # indefinite Hessian (far from a minimum): Gauss-Newton with Levenberg damping
            if p == 1:
                pd = H[:, 0, 0] > 0
            else:
                pd = (H[:, 0, 0] > 0) & (np.linalg.det(H) > 0)
            damp = 1e-9 * np.trace(G, axis1=1, axis2=2) + 1e-300
            H = np.where(pd[:, None, None], H, G + damp[:, None, None] * np.eye(p))
            # active set: a clamped parameter at its bound whose gradient points outwards
            at_lo = ~per & (ua <= lo) & (g > 0)
            at_hi = ~per & (ua >= hi) & (g < 0)
            fixed = at_lo | at_hi
            g = np.where(fixed, 0.0, g)
            for k in range(p):
                H[fixed[:, k], k, :] = 0
                H[fixed[:, k], :, k] = 0
                H[fixed[:, k], k, k] = 1
            step = -np.linalg.solve(H, g[..., None])[..., 0]
            step = np.where(np.isfinite(step), step, 0.0)
            # backtracking on the squared distance
            f0 = _dot(r, r)
            alpha = np.ones(act.size)
            un = _wrap(ua + step, lo, hi, per)
            for _ in range(30):
                xn = self.evaluate(un)
                fn = _dot(xn - qa, xn - qa)
                worse = fn > f0 * (1 + 1e-15) + 1e-300
                if not np.any(worse):
                    break
                alpha[worse] *= 0.5
                un[worse] = _wrap(ua[worse] + alpha[worse, None] * step[worse], lo, hi, per)
            moved = np.abs(un - ua)
            moved = np.minimum(moved, np.where(per, (hi - lo) - moved, np.inf))
            u[act] = un
            done = np.all(moved <= tol, axis=1) | ~np.any(np.abs(g) > 0, axis=1)
            act = act[~done]
        return u

    def closest_params(self, query: Array) -> Array:
        """Parameters (N, p) of the closest model points to ``query`` (N, dim)."""
        self._seeds()
        q = np.asarray(query, dtype=np.float64)
        _, i = self._seed_tree.query(q, k=1)
        return self._newton(q, self._seed_u[i].copy())

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        qd = q[:, :self.dim]
        u = self.closest_params(qd)
        x = self.evaluate(u)
        p3 = _pad3(x)
        return ClosestPoints(p3, self._normals_at(u, q, p3), np.linalg.norm(q - p3, axis=1),
                             np.full(q.shape[0], -1, dtype=np.intp), params=u)

    def sample_points(self, spacing: float) -> Array:
        return _pad3(self.grid_samples(spacing))

    def bounds(self) -> Tuple[Array, Array]:
        x = _pad3(self._grid_points([512] if self.nparams == 1 else [96, 96])[1])
        return x.min(axis=0), x.max(axis=0)


class ParametricCurve(_ParametricModel):
    """
    A parametric curve ``x(u)``, u in ``domain`` = (lo, hi), in 2D or 3D (B&M Sec. III.D).

    ``x(u)`` maps (N,) to (N, dim); ``dx(u)`` is dx/du (N, dim); ``d2x`` is optional (central
    differences of ``dx`` otherwise). ``periodic`` wraps u (a closed curve), otherwise u is
    clamped to the domain so endpoints can be closest. Normals: for 2D the in-plane normal
    ``(t_y, -t_x)`` of the unit tangent t (outward for a counter-clockwise closed curve); for 3D
    the unit vector from the closest point to the query (zero on the curve).
    """

    nparams = 1

    def __init__(self, x: Callable, dx: Callable, domain=(0.0, 1.0), periodic: bool = False,
                 d2x: Optional[Callable] = None, dim: Optional[int] = None,
                 grid: Optional[int] = None, name: str = 'parametric_curve') -> None:
        if dim is None:
            dim = int(np.asarray(x(np.array([float(np.mean(domain))]))).shape[-1])
        super().__init__(x, dx, domain, periodic, d2x, dim,
                         None if grid is None else (grid,), name)

    def _normals_at(self, u: Array, q: Array, p3: Array) -> Array:
        if self.dim == 3:
            return _towards(q, p3, self.scale)
        t, _ = _unit(self._derivs(u)[0])
        return _pad3(np.stack([t[:, 1], -t[:, 0]], axis=1))

    @staticmethod
    def circle(center=(0, 0), radius: float = 1.0) -> 'ParametricCurve':
        c, r = _vec(center, 2, 'center'), _positive(radius, 'radius')
        return ParametricCurve(
            lambda u: c + r * np.stack([np.cos(u), np.sin(u)], axis=1),
            lambda u: r * np.stack([-np.sin(u), np.cos(u)], axis=1),
            (0.0, 2 * np.pi), periodic=True,
            d2x=lambda u: -r * np.stack([np.cos(u), np.sin(u)], axis=1), dim=2, name='circle')

    @staticmethod
    def ellipse(center=(0, 0), radii=(1.0, 0.5), angle: float = 0.0) -> 'ParametricCurve':
        c, a = _vec(center, 2, 'center'), _radii(radii, 2, 'ellipse')
        R = _rotation_2d(angle)
        return ParametricCurve(
            lambda u: c + np.stack([a[0] * np.cos(u), a[1] * np.sin(u)], axis=1) @ R.T,
            lambda u: np.stack([-a[0] * np.sin(u), a[1] * np.cos(u)], axis=1) @ R.T,
            (0.0, 2 * np.pi), periodic=True,
            d2x=lambda u: -np.stack([a[0] * np.cos(u), a[1] * np.sin(u)], axis=1) @ R.T,
            dim=2, name='ellipse')

    @staticmethod
    def helix(center=(0, 0, 0), radius: float = 1.0, pitch: float = 0.5, turns: float = 2.0
              ) -> 'ParametricCurve':
        """Helix about z: ``c + (r cos u, r sin u, pitch u / 2 pi)``, u in [0, 2 pi turns]."""
        c, r = _vec(center, 3, 'center'), _positive(radius, 'radius')
        k = float(pitch) / (2 * np.pi)
        return ParametricCurve(
            lambda u: c + np.stack([r * np.cos(u), r * np.sin(u), k * u], axis=1),
            lambda u: np.stack([-r * np.sin(u), r * np.cos(u), np.full_like(u, k)], axis=1),
            (0.0, 2 * np.pi * _positive(turns, 'turns')),
            d2x=lambda u: np.stack([-r * np.cos(u), -r * np.sin(u), np.zeros_like(u)], axis=1),
            dim=3, name='helix')


class ParametricSurface(_ParametricModel):
    """
    A parametric surface ``x(u, v)`` on a rectangular domain (Besl & McKay Sec. III.E).

    ``x(u, v)`` maps two (N,) arrays to (N, 3); ``dx(u, v)`` returns the pair (x_u, x_v);
    ``d2x(u, v)`` the triple (x_uu, x_uv, x_vv), optional. ``domain`` is ((u0, u1), (v0, v1));
    ``periodic`` a pair of flags. Normals are ``x_u x x_v`` normalised (near a degenerate point
    such as a sphere's pole, the direction to the query, or the normal just beside it).
    """

    nparams = 2

    def __init__(self, x: Callable, dx: Callable, domain=((0.0, 1.0), (0.0, 1.0)),
                 periodic=(False, False), d2x: Optional[Callable] = None,
                 grid: Optional[Tuple[int, int]] = None, name: str = 'parametric_surface'
                 ) -> None:
        super().__init__(x, dx, domain, periodic, d2x, 3, grid, name)

    def _normals_at(self, u: Array, q: Array, p3: Array) -> Array:
        xu, xv = self._derivs(u)
        cross = np.cross(xu, xv)
        n, norm = _unit(cross)
        scale = np.linalg.norm(xu, axis=1) * np.linalg.norm(xv, axis=1)
        bad = ~(norm > 1e-9 * np.maximum(scale, 1e-300)) | (scale == 0)
        if np.any(bad):
            to_q, dq = _unit(q[bad] - p3[bad])
            nudged = _wrap(u[bad] + 1e-4 * (self.hi - self.lo) * np.sign(
                0.5 * (self.lo + self.hi) - u[bad] + 1e-300), self.lo, self.hi, self.periodic)
            xu2, xv2 = self._derivs(nudged)
            n2 = _unit(np.cross(xu2, xv2))[0]
            n2 = np.where((_dot(n2, to_q) < 0)[:, None] & (dq > 0)[:, None], -n2, n2)
            n[bad] = np.where((dq > 1e-12 * self.scale)[:, None],
                              np.sign(_dot(to_q, n2) + 1e-300)[:, None] * to_q, n2)
        return n

    @staticmethod
    def plane(point=(0, 0, 0), normal=(0, 0, 1), size: float = 1.0) -> 'ParametricSurface':
        """Square patch of side ``size`` centred at ``point``."""
        p, R = _vec(point, 3, 'point'), _frame_from_axis(normal)
        e1, e2 = R[:, 0], R[:, 1]
        h = 0.5 * _positive(size, 'size')
        return ParametricSurface(
            lambda u, v: p + u[:, None] * e1 + v[:, None] * e2,
            lambda u, v: (np.broadcast_to(e1, (len(u), 3)), np.broadcast_to(e2, (len(u), 3))),
            ((-h, h), (-h, h)),
            d2x=lambda u, v: (np.zeros((len(u), 3)),) * 3, grid=(32, 32), name='plane')

    @staticmethod
    def sphere(center=(0, 0, 0), radius: float = 1.0) -> 'ParametricSurface':
        """Longitude u in [0, 2 pi) (periodic), latitude v in [-pi/2, pi/2]."""
        c, r = _vec(center, 3, 'center'), _positive(radius, 'radius')

        def x(u, v):
            return c + r * np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)

        def dx(u, v):
            return (r * np.stack([-np.cos(v) * np.sin(u), np.cos(v) * np.cos(u),
                                  np.zeros_like(u)], 1),
                    r * np.stack([-np.sin(v) * np.cos(u), -np.sin(v) * np.sin(u), np.cos(v)], 1))

        def d2x(u, v):
            return (r * np.stack([-np.cos(v) * np.cos(u), -np.cos(v) * np.sin(u),
                                  np.zeros_like(u)], 1),
                    r * np.stack([np.sin(v) * np.sin(u), -np.sin(v) * np.cos(u),
                                  np.zeros_like(u)], 1),
                    r * np.stack([-np.cos(v) * np.cos(u), -np.cos(v) * np.sin(u), -np.sin(v)], 1))
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (-np.pi / 2, np.pi / 2)),
                                 periodic=(True, False), d2x=d2x, grid=(128, 65), name='sphere')

    @staticmethod
    def cylinder(center=(0, 0, 0), axis=(0, 0, 1), radius: float = 1.0, height: float = 2.0
                 ) -> 'ParametricSurface':
        """Lateral surface of height ``height`` centred at ``center``: angle u, axial v."""
        c, R = _vec(center, 3, 'center'), _frame_from_axis(axis)
        r, h = _positive(radius, 'radius'), 0.5 * _positive(height, 'height')
        e1, e2, a = R[:, 0], R[:, 1], R[:, 2]

        def x(u, v):
            return c + r * (np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2) + v[:, None] * a

        def dx(u, v):
            return (r * (-np.sin(u)[:, None] * e1 + np.cos(u)[:, None] * e2),
                    np.broadcast_to(a, (len(u), 3)))

        def d2x(u, v):
            z = np.zeros((len(u), 3))
            return (-r * (np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2), z, z)
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (-h, h)), periodic=(True, False),
                                 d2x=d2x, grid=(128, 64), name='cylinder')

    @staticmethod
    def torus(center=(0, 0, 0), axis=(0, 0, 1), major_radius: float = 1.0,
              minor_radius: float = 0.25) -> 'ParametricSurface':
        """Torus: u around the axis, v around the tube, both periodic."""
        c, Rm = _vec(center, 3, 'center'), _frame_from_axis(axis)
        R0, r0 = _positive(major_radius, 'major_radius'), _positive(minor_radius, 'minor_radius')
        e1, e2, a = Rm[:, 0], Rm[:, 1], Rm[:, 2]

        def radial(u):
            return np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2

        def tangent(u):
            return -np.sin(u)[:, None] * e1 + np.cos(u)[:, None] * e2

        def x(u, v):
            return c + (R0 + r0 * np.cos(v))[:, None] * radial(u) + (r0 * np.sin(v))[:, None] * a

        def dx(u, v):
            return ((R0 + r0 * np.cos(v))[:, None] * tangent(u),
                    (-r0 * np.sin(v))[:, None] * radial(u) + (r0 * np.cos(v))[:, None] * a)

        def d2x(u, v):
            return (-(R0 + r0 * np.cos(v))[:, None] * radial(u),
                    (-r0 * np.sin(v))[:, None] * tangent(u),
                    (-r0 * np.cos(v))[:, None] * radial(u) - (r0 * np.sin(v))[:, None] * a)
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (0, 2 * np.pi)),
                                 periodic=(True, True), d2x=d2x, grid=(128, 48), name='torus')

    @staticmethod
    def ellipsoid(center=(0, 0, 0), radii=(1.0, 0.7, 0.5), rotation=None, rotvec=None
                  ) -> 'ParametricSurface':
        c, R = _vec(center, 3, 'center'), _rotation(rotation, rotvec)
        a = _radii(radii, 3, 'ellipsoid')
        A = R * a          # columns scaled: x = c + R diag(a) s(u, v)

        def x(u, v):
            return c + np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1) @ A.T

        def dx(u, v):
            return (np.stack([-np.cos(v) * np.sin(u), np.cos(v) * np.cos(u),
                              np.zeros_like(u)], 1) @ A.T,
                    np.stack([-np.sin(v) * np.cos(u), -np.sin(v) * np.sin(u), np.cos(v)], 1) @ A.T)
        return ParametricSurface(x, dx, ((0, 2 * np.pi), (-np.pi / 2, np.pi / 2)),
                                 periodic=(True, False), grid=(160, 81), name='ellipsoid')
