"""
Implicit curves ``f(x, y) = 0`` and surfaces ``f(x) = 0`` (Besl & McKay 1992, Sec. III.F).

Closest points by Newton's method on the Lagrange conditions
``x - q + lambda grad f(x) = 0, f(x) = 0`` from the nearest point of a dense sampling of the
zero set, with step halving; the result is verified to be no farther than that sample, and
SLSQP is the fallback where Newton does not converge. The built-in primitives sample their
zero sets with the matching parametric form.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from ..voxel import voxel_downsample
from .base import (_dot, _frame_from_axis, _pad3, _positive, _radii, _rotation, _rotation_2d,
                   _unit, _vec, Array, ClosestPoints, Model)
from .parametric import ParametricCurve, ParametricSurface


def _finite_difference_jacobian(fun: Callable[[Array], Array], x: Array, h: Array) -> Array:
    """Central-difference Jacobian of a vector field (N, d) -> (N, d), returns (N, d, d)."""
    n, d = x.shape
    out = np.empty((n, d, d))
    for j in range(d):
        e = np.zeros(d)
        e[j] = h
        out[:, :, j] = (fun(x + e) - fun(x - e)) / (2 * h)
    return out


def _spow(x: Array, e: float) -> Array:
    """Signed power ``sign(x) |x|^e``."""
    return np.sign(x) * np.abs(x) ** e


def _ellipsoid_functions(c: Array, R: Array, a: Array
                         ) -> Tuple[Callable[[Array], Array], Callable[[Array], Array]]:
    """
    Return f and grad f of the ellipsoid (or, in 2D, ellipse) ``sum (y_i / a_i)^2 = 1``.

    ``y = R^T (x - c)``; f is scaled by the mean semi-axis so that ``|grad f|`` is about 1 on
    the zero set.
    """
    w = 1.0 / (a * a)

    def f(x):
        y = (x - c) @ R
        return 0.5 * a.mean() * (_dot(y * y, w) - 1.0)

    def grad(x):
        return a.mean() * ((x - c) @ R * w) @ R.T
    return f, grad


class _ImplicitModel(Model):
    """Common machinery of ImplicitCurve (d = 2) and ImplicitSurface (d = 3)."""

    def __init__(self, f: Callable[[Array], Array], grad: Callable[[Array], Array],
                 bounds: Tuple[Sequence[float], Sequence[float]],
                 hessian: Optional[Callable[[Array], Array]] = None,
                 sampler: Optional[Callable[[float], Array]] = None,
                 seed_spacing: Optional[float] = None,
                 exact: Optional[Callable[[Array], Tuple[Array, Array]]] = None,
                 name: str = 'implicit') -> None:
        d = self.dim
        lo, hi = _vec(bounds[0], d, 'bounds[0]'), _vec(bounds[1], d, 'bounds[1]')
        if np.any(hi <= lo):
            raise ValueError(f'bounds must have min < max, got {lo} and {hi}')
        self.f, self.grad, self.hessian = f, grad, hessian
        self._lo, self._hi = lo, hi
        self.scale = float(np.linalg.norm(hi - lo))
        self._sampler = sampler
        self._exact = exact
        self.name = name
        self.seed_spacing = float(seed_spacing) if seed_spacing else self.scale / 200.0
        self._seeds: Optional[Array] = None
        self._seed_tree: Optional[cKDTree] = None
        self.last_fallbacks = 0

    # -- zero-set sampling ----------------------------------------------------------------
    def _project(self, x: Array, iterations: int = 30) -> Tuple[Array, Array]:
        """Newton steps along the gradient onto f = 0; returns (points, converged mask)."""
        x = x.copy()
        ok = np.zeros(x.shape[0], dtype=bool)
        for _ in range(iterations):
            fx, g = self.f(x), self.grad(x)
            gg = _dot(g, g)
            with np.errstate(invalid='ignore', divide='ignore'):
                step = np.where(gg[:, None] > 0, (fx / gg)[:, None] * g, 0.0)
            x = x - step
            ok = np.linalg.norm(step, axis=1) <= 1e-12 * self.scale
            if np.all(ok):
                break
        ok &= np.abs(self.f(x)) <= 1e-9 * np.linalg.norm(self.grad(x), axis=1) * self.scale
        return x, ok

    def _zero_set_samples(self, spacing: float) -> Array:
        if self._sampler is not None:
            pts = np.asarray(self._sampler(spacing), dtype=np.float64)[:, :self.dim]
        else:
            ext = self._hi - self._lo
            res = np.maximum(2, np.ceil(ext / (0.5 * spacing)).astype(int) + 1)
            if np.prod(res) > 4_000_000:
                raise ValueError(f'{self.name}: spacing {spacing:g} needs a {res} grid over '
                                 f'the bounds; use a larger spacing')
            axes = [np.linspace(self._lo[k], self._hi[k], res[k]) for k in range(self.dim)]
            grid = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, self.dim)
            fx = self.f(grid)
            gn = np.linalg.norm(self.grad(grid), axis=1)
            cell = float(np.linalg.norm(ext / (res - 1)))
            with np.errstate(invalid='ignore', divide='ignore'):
                near = np.abs(fx) <= gn * cell
            pts, ok = self._project(grid[near])
            pts = pts[ok]
            inside = np.all((pts >= self._lo - cell) & (pts <= self._hi + cell), axis=1)
            pts = pts[inside]
        if pts.shape[0] == 0:
            raise ValueError(f'{self.name}: found no points of the zero set within the bounds')
        keep = voxel_downsample(_pad3(pts), spacing)
        return pts[keep]

    def seeds(self) -> Array:
        """Return the dense zero-set sampling that starts every closest-point search, (M, d)."""
        if self._seeds is None:
            self._seeds = self._zero_set_samples(self.seed_spacing)
            self._seed_tree = cKDTree(self._seeds)
        return self._seeds

    # -- closest point --------------------------------------------------------------------
    def _hess(self, x: Array) -> Array:
        if self.hessian is not None:
            return self.hessian(x)
        return _finite_difference_jacobian(self.grad, x, 1e-6 * self.scale)

    def _kkt_residual(self, q: Array, x: Array, lam: Array) -> Tuple[Array, Array, Array]:
        g = self.grad(x)
        r = np.concatenate([x - q + lam[:, None] * g, self.f(x)[:, None]], axis=1)
        return r, g, np.linalg.norm(r, axis=1)

    def _newton(self, q: Array, x: Array, max_iter: int = 60) -> Tuple[Array, Array]:
        """Newton on the Lagrange conditions of min |x - q|^2 s.t. f(x) = 0 (B&M Sec. III.F)."""
        n, d = x.shape
        g = self.grad(x)
        gg = np.maximum(_dot(g, g), 1e-300)
        lam = -_dot(g, x - q) / gg
        tol = 1e-13 * self.scale
        conv = np.zeros(n, dtype=bool)
        act = np.arange(n)
        eye = np.eye(d)
        for _ in range(max_iter):
            if act.size == 0:
                break
            xa, la, qa = x[act], lam[act], q[act]
            r, ga, rn = self._kkt_residual(qa, xa, la)
            gn = np.linalg.norm(ga, axis=1)
            done = (np.linalg.norm(r[:, :d], axis=1) <= tol) & \
                (np.abs(r[:, d]) <= tol * np.maximum(gn, 1e-300))
            conv[act[done]] = True
            keep = ~done
            act, xa, la, qa, r, ga, rn = (act[keep], xa[keep], la[keep], qa[keep], r[keep],
                                          ga[keep], rn[keep])
            if act.size == 0:
                break
            J = np.zeros((act.size, d + 1, d + 1))
            J[:, :d, :d] = eye + la[:, None, None] * self._hess(xa)
            J[:, :d, d] = ga
            J[:, d, :d] = ga
            try:
                step = np.linalg.solve(J, -r[..., None])[..., 0]
            except np.linalg.LinAlgError:
                step = np.stack([np.linalg.lstsq(Jk, -rk, rcond=None)[0]
                                 for Jk, rk in zip(J, r)])
            step = np.where(np.isfinite(step), step, 0.0)
            alpha = np.ones(act.size)
            xn, ln = xa + step[:, :d], la + step[:, d]
            for _ in range(12):
                _, _, rn_new = self._kkt_residual(qa, xn, ln)
                worse = ~(rn_new < rn) & (rn_new > tol)
                if not np.any(worse):
                    break
                alpha[worse] *= 0.5
                xn[worse] = xa[worse] + alpha[worse, None] * step[worse, :d]
                ln[worse] = la[worse] + alpha[worse] * step[worse, d]
            x[act], lam[act] = xn, ln
        if act.size:
            r, ga, _ = self._kkt_residual(q[act], x[act], lam[act])
            gn = np.linalg.norm(ga, axis=1)
            ok = (np.linalg.norm(r[:, :d], axis=1) <= 1e-9 * self.scale) & \
                (np.abs(r[:, d]) <= 1e-9 * self.scale * gn)
            conv[act[ok]] = True
        return x, conv

    def _constrained(self, q: Array, x0: Array) -> Array:
        """
        Fallback: SLSQP on min |x - q|^2 s.t. f(x) = 0, one query at a time.

        Used where Newton did not converge or ended farther than its seed (e.g. at the
        creases of a superquadric with an exponent above 1, where f is not twice
        differentiable).
        """
        out = x0.copy()
        s = self.scale
        for k in range(q.shape[0]):
            qk = q[k] / s

            def obj(y, qk=qk):
                r = y - qk
                return 0.5 * float(r @ r), r

            cons = {'type': 'eq', 'fun': lambda y: self.f((y * s)[None])[0],
                    'jac': lambda y: self.grad((y * s)[None])[0] * s}
            res = minimize(obj, x0[k] / s, jac=True, method='SLSQP', constraints=[cons],
                           options={'ftol': 1e-16, 'maxiter': 200})
            y, _ = self._project(res.x[None] * s, iterations=50)
            out[k] = y[0]
        return out

    def _closest_local(self, q: Array) -> Tuple[Array, Array]:
        """Closest points (N, d) on f = 0 and the number of queries that needed the fallback."""
        self.seeds()
        d_seed, i_seed = self._seed_tree.query(q, k=1)
        x0 = self._seeds[i_seed].copy()
        x, conv = self._newton(q, x0.copy())
        dist = np.linalg.norm(x - q, axis=1)
        slack = 1e-9 * self.scale
        bad = ~conv | ~(dist <= d_seed + slack) | ~np.all(np.isfinite(x), axis=1)
        self.last_fallbacks = int(bad.sum())
        if np.any(bad):
            xb = self._constrained(q[bad], x0[bad])
            xb2, conv2 = self._newton(q[bad], xb.copy())
            db = np.linalg.norm(xb - q[bad], axis=1)
            db2 = np.linalg.norm(xb2 - q[bad], axis=1)
            use2 = conv2 & (db2 <= db + slack)
            xb[use2] = xb2[use2]
            fallback_d = np.linalg.norm(xb - q[bad], axis=1)
            # keep the seed itself if every search came out farther (never worse than sampling)
            worse = ~(fallback_d <= d_seed[bad] + slack)
            xb[worse] = x0[bad][worse]
            x[bad] = xb
        return x, bad

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        if self._exact is not None:
            p, normals = self._exact(q[:, :self.dim])
        else:
            p, _ = self._closest_local(q[:, :self.dim])
            normals = _unit(self.grad(p))[0]
        p3 = _pad3(p)
        n3 = _pad3(normals)
        return ClosestPoints(p3, n3, np.linalg.norm(q - p3, axis=1),
                             np.full(q.shape[0], -1, dtype=np.intp))

    def value(self, points: Array) -> Array:
        """Evaluate f at ``points`` (N, d)."""
        return self.f(np.asarray(points, dtype=np.float64)[:, :self.dim])

    def sample_points(self, spacing: float) -> Array:
        return _pad3(self._zero_set_samples(self._check_spacing(spacing)))

    def bounds(self) -> Tuple[Array, Array]:
        return _pad3(self._lo), _pad3(self._hi)


class ImplicitSurface(_ImplicitModel):
    """
    An implicit surface ``f(x) = 0`` in 3D with its gradient (Besl & McKay Sec. III.F).

    ``f`` and ``grad`` map (N, 3) to (N,) and (N, 3); ``hessian`` (N, 3, 3) is optional (central
    differences of ``grad`` otherwise, which only affects the convergence rate, not the
    solution). ``bounds`` (min, max) is the region whose zero set is sampled to start each
    search (the seed spacing defaults to 1/200 of its diagonal); ``sampler(spacing)`` may
    supply points of the zero set instead. Normals are ``grad f / |grad f|``.
    """

    dim = 3

    @staticmethod
    def plane(point=(0, 0, 0), normal=(0, 0, 1), size: float = 1.0) -> 'ImplicitSurface':
        """Build the infinite plane through ``point``; ``size`` is the square sampled for seeds."""
        p, R = _vec(point, 3, 'point'), _frame_from_axis(normal)
        nrm = R[:, 2]
        half = 0.5 * float(size)

        def f(x):
            return (x - p) @ nrm

        def grad(x):
            return np.broadcast_to(nrm, x.shape).copy()

        def exact(q):
            return q - ((q - p) @ nrm)[:, None] * nrm, np.broadcast_to(nrm, q.shape).copy()

        corners = p + np.array([[i, j, 0.0] for i in (-half, half) for j in (-half, half)]) @ R.T
        para = ParametricSurface.plane(point, normal, size)
        pad = half * 1e-3
        return ImplicitSurface(f, grad, (corners.min(0) - pad, corners.max(0) + pad),
                               hessian=lambda x: np.zeros((x.shape[0], 3, 3)),
                               sampler=para.grid_samples, exact=exact, name='plane')

    @staticmethod
    def sphere(center=(0, 0, 0), radius: float = 1.0, exact: bool = True
               ) -> 'ImplicitSurface':
        """Sphere ``(|x - c|^2 - r^2) / (2 r) = 0``; closed-form closest point if ``exact``."""
        c, r = _vec(center, 3, 'center'), _positive(radius, 'radius')

        def f(x):
            d = x - c
            return (_dot(d, d) - r * r) / (2 * r)

        def grad(x):
            return (x - c) / r

        def closest(q):
            n, norm = _unit(q - c)
            n[norm == 0] = [0, 0, 1.0]
            return c + r * n, n

        para = ParametricSurface.sphere(center, radius)
        return ImplicitSurface(f, grad, (c - 1.01 * r, c + 1.01 * r),
                               hessian=lambda x: np.broadcast_to(np.eye(3) / r,
                                                                 (x.shape[0], 3, 3)).copy(),
                               sampler=para.grid_samples, exact=closest if exact else None,
                               name='sphere')

    @staticmethod
    def cylinder(center=(0, 0, 0), axis=(0, 0, 1), radius: float = 1.0, height: float = 2.0,
                 exact: bool = True) -> 'ImplicitSurface':
        """
        Infinite circular cylinder about ``axis`` through ``center``.

        ``height`` only bounds the part sampled for seeds and by :meth:`sample_points`.
        """
        c, R, r = _vec(center, 3, 'center'), _frame_from_axis(axis), _positive(radius, 'radius')
        _positive(height, 'height')
        a = R[:, 2]
        P = np.eye(3) - np.outer(a, a)

        def f(x):
            d = (x - c) @ P
            return (_dot(d, d) - r * r) / (2 * r)

        def grad(x):
            return (x - c) @ P / r

        def closest(q):
            rel = q - c
            ax = rel @ a
            n, norm = _unit(rel @ P)
            n[norm == 0] = R[:, 0]
            return c + ax[:, None] * a + r * n, n

        para = ParametricSurface.cylinder(center, axis, radius, height)
        lo, hi = para.bounds()
        return ImplicitSurface(f, grad, (lo - 0.01 * r, hi + 0.01 * r),
                               hessian=lambda x: np.broadcast_to(P / r,
                                                                 (x.shape[0], 3, 3)).copy(),
                               sampler=para.grid_samples, exact=closest if exact else None,
                               name='cylinder')

    @staticmethod
    def torus(center=(0, 0, 0), axis=(0, 0, 1), major_radius: float = 1.0,
              minor_radius: float = 0.25, exact: bool = True) -> 'ImplicitSurface':
        """Ring torus ``(|x|^2 + R^2 - r^2)^2 - 4 R^2 (x^2 + y^2) = 0`` in its local frame."""
        c, Rm = _vec(center, 3, 'center'), _frame_from_axis(axis)
        R0, r0 = _positive(major_radius, 'major_radius'), _positive(minor_radius, 'minor_radius')
        if r0 >= R0:
            raise ValueError('torus needs minor_radius < major_radius (a ring torus)')
        s = 1.0 / (4 * R0 ** 3)

        def f(x):
            y = (x - c) @ Rm
            k = _dot(y, y) + R0 * R0 - r0 * r0
            return s * (k * k - 4 * R0 * R0 * (y[:, 0] ** 2 + y[:, 1] ** 2))

        def grad(x):
            y = (x - c) @ Rm
            k = _dot(y, y) + R0 * R0 - r0 * r0
            gl = 4 * k[:, None] * y
            gl[:, :2] -= 8 * R0 * R0 * y[:, :2]
            return s * gl @ Rm.T

        def closest(q):
            y = (q - c) @ Rm
            rad, rn = _unit(np.column_stack([y[:, :2], np.zeros(len(y))]))
            rad[rn == 0] = [1.0, 0, 0]
            ring = R0 * rad                      # closest point of the tube's centre circle
            n, nn = _unit(y - ring)
            n[nn == 0] = rad[nn == 0]
            return (ring + r0 * n) @ Rm.T + c, n @ Rm.T

        para = ParametricSurface.torus(center, axis, major_radius, minor_radius)
        lo, hi = para.bounds()
        return ImplicitSurface(f, grad, (lo - 0.01 * r0, hi + 0.01 * r0),
                               sampler=para.grid_samples, exact=closest if exact else None,
                               name='torus')

    @staticmethod
    def ellipsoid(center=(0, 0, 0), radii=(1.0, 0.7, 0.5), rotation=None, rotvec=None
                  ) -> 'ImplicitSurface':
        """Ellipsoid ``sum (y_i / a_i)^2 = 1`` with ``y = R^T (x - c)`` (Newton-solved)."""
        c, R = _vec(center, 3, 'center'), _rotation(rotation, rotvec)
        a = _radii(radii, 3, 'ellipsoid')
        f, grad = _ellipsoid_functions(c, R, a)
        H = R @ np.diag(1.0 / (a * a)) @ R.T * a.mean()
        para = ParametricSurface.ellipsoid(center, radii, rotation=R)
        lo, hi = para.bounds()
        return ImplicitSurface(f, grad, (lo - 0.01 * a.min(), hi + 0.01 * a.min()),
                               hessian=lambda x: np.broadcast_to(H, (x.shape[0], 3, 3)).copy(),
                               sampler=para.grid_samples, name='ellipsoid')

    @staticmethod
    def superquadric(center=(0, 0, 0), radii=(1.0, 1.0, 1.0), e1: float = 0.5,
                     e2: float = 0.5, rotation=None, rotvec=None) -> 'ImplicitSurface':
        """
        Build a superellipsoid (Barr 1981).

        ``F = ((|x/a1|^(2/e2) + |y/a2|^(2/e2))^(e2/e1) + |z/a3|^(2/e1))`` and
        ``f = F^(e1/2) - 1`` (a radial, degree-1 form of the same zero set). Exponents ``e1``
        (north-south) and ``e2`` (east-west) in (0, 2].
        """
        c, R = _vec(center, 3, 'center'), _rotation(rotation, rotvec)
        a = _radii(radii, 3, 'superquadric')
        e1, e2 = float(e1), float(e2)
        if not (0 < e1 <= 2 and 0 < e2 <= 2):
            raise ValueError(f'superquadric exponents must be in (0, 2], got e1={e1}, e2={e2}')
        am = float(a.mean())

        def parts(x):
            y = (x - c) @ R / a
            ay = np.abs(y)
            px, py = ay[:, 0] ** (2 / e2), ay[:, 1] ** (2 / e2)
            s = px + py
            pz = ay[:, 2] ** (2 / e1)
            F = s ** (e2 / e1) + pz
            return y, ay, s, F

        def f(x):
            _, _, _, F = parts(x)
            return am * (F ** (e1 / 2) - 1.0)

        def grad(x):
            y, ay, s, F = parts(x)
            with np.errstate(invalid='ignore', divide='ignore'):
                ss = np.where(s > 0, s ** (e2 / e1 - 1), 0.0)
                dF = np.empty_like(y)
                dF[:, :2] = (2 / e1) * ss[:, None] * ay[:, :2] ** (2 / e2 - 1) * np.sign(y[:, :2])
                dF[:, 2] = (2 / e1) * ay[:, 2] ** (2 / e1 - 1) * np.sign(y[:, 2])
                lead = np.where(F > 0, (e1 / 2) * F ** (e1 / 2 - 1), 0.0)
            gl = am * lead[:, None] * dF / a
            return np.where(np.isfinite(gl), gl, 0.0) @ R.T

        def sampler(spacing):
            m = int(np.clip(np.ceil(2 * np.pi * a.max() / spacing), 16, 2000))
            eta = np.linspace(-np.pi / 2, np.pi / 2, m // 2 + 1)
            om = np.linspace(-np.pi, np.pi, m, endpoint=False)
            ge, go = np.meshgrid(eta, om, indexing='ij')
            ce, se, co, so = (_spow(np.cos(ge), e1), _spow(np.sin(ge), e1),
                              _spow(np.cos(go), e2), _spow(np.sin(go), e2))
            y = np.stack([a[0] * ce * co, a[1] * ce * so, a[2] * se], axis=-1).reshape(-1, 3)
            return y @ R.T + c

        ext = np.abs(R) @ a
        return ImplicitSurface(f, grad, (c - 1.01 * ext, c + 1.01 * ext), sampler=sampler,
                               name='superquadric')


class ImplicitCurve(_ImplicitModel):
    """
    An implicit plane curve ``f(x, y) = 0`` with its gradient (Besl & McKay Sec. III.F).

    As :class:`ImplicitSurface` in 2D: ``f`` (N, 2) -> (N,), ``grad`` (N, 2) -> (N, 2),
    ``bounds`` 2-vectors. Queries may be (N, 2) or (N, 3) (z is the distance off the plane);
    answers are (N, 3) with z = 0 and in-plane normals ``grad f / |grad f|``.
    """

    dim = 2

    @staticmethod
    def circle(center=(0, 0), radius: float = 1.0, exact: bool = True) -> 'ImplicitCurve':
        c, r = _vec(center, 2, 'center'), _positive(radius, 'radius')

        def closest(q):
            n, norm = _unit(q - c)
            n[norm == 0] = [1.0, 0]
            return c + r * n, n

        para = ParametricCurve.circle(center, radius)
        return ImplicitCurve(lambda x: (_dot(x - c, x - c) - r * r) / (2 * r),
                             lambda x: (x - c) / r, (c - 1.01 * r, c + 1.01 * r),
                             sampler=para.grid_samples, exact=closest if exact else None,
                             name='circle')

    @staticmethod
    def ellipse(center=(0, 0), radii=(1.0, 0.5), angle: float = 0.0) -> 'ImplicitCurve':
        """Ellipse with semi-axes ``radii`` rotated by ``angle`` radians (Newton-solved)."""
        c, a = _vec(center, 2, 'center'), _radii(radii, 2, 'ellipse')
        f, grad = _ellipsoid_functions(c, _rotation_2d(angle), a)
        para = ParametricCurve.ellipse(center, radii, angle)
        lo, hi = para.bounds()
        return ImplicitCurve(f, grad, (lo[:2] - 0.01 * a.min(), hi[:2] + 0.01 * a.min()),
                             sampler=para.grid_samples, name='ellipse')
