"""
Correlative scan matching in 2-D: an exhaustive, multi-resolution search over (x, y, theta).

Olson, "Real-time correlative scan matching", ICRA 2009. The reference points (a local map)
are rasterised into a lookup table whose cell holds the likelihood of a scan point falling
there, ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance to the nearest reference point
(Sec. III-A; :class:`LikelihoodGrid`). A pose's score is the mean likelihood of the scan's
points put there with it; the best pose in a window around a prediction is found by
evaluating every pose of the window on a lattice (a grid cell in x and y, ``angular_step``
in theta) rather than by descending from one starting point, so that a prediction that is
far off (a spin the motion prior did not foresee, people crowding the scan) cannot lead
to a wrong local optimum as ICP can.

Speed comes from Olson's two resolutions (Sec. IV-B): a coarse table whose cell holds the
maximum of the fine table over the ``f x f`` cells of the translations it stands for (a
sliding-window maximum, so that a coarse score bounds every fine score of its block from
above, as in the precomputation grids of Hess et al., ICRA 2016). All coarse blocks of all
angles are scored, then expanded best first at the fine resolution until the best fine
score found is at least the bound of the next block (branch and bound): the result is the
exhaustive search's optimum on the fine lattice, at a fraction of its cost.

numpy and scipy only (no ROS); points are (N, 2) or (N, 3) arrays of which x, y are used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
from scipy import ndimage

__all__ = ['CorrelativeMatch', 'LikelihoodGrid', 'correlative_match', 'pose2d', 'matrix2d']


def pose2d(T: np.ndarray) -> np.ndarray:
    """Return (x, y, theta) of a 3x3 or 4x4 planar transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape not in ((3, 3), (4, 4)):
        raise ValueError(f'pose2d needs a 3x3 or 4x4 transform, got shape {T.shape}')
    t = T[:2, -1]
    return np.array([t[0], t[1], np.arctan2(T[1, 0], T[0, 0])])


def matrix2d(x: float, y: float, theta: float) -> np.ndarray:
    """Return the 4x4 transform of the planar pose (x, y, theta): z, roll, pitch zero."""
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def _xy(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f'{name} must have shape (N, 2) or (N, 3), got {pts.shape}')
    pts = pts[:, :2]
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] == 0:
        raise ValueError(f'{name} has no finite points')
    return pts


class LikelihoodGrid:
    """
    Rasterised likelihood of the reference points (Olson's lookup table), with coarse bounds.

    Parameters
    ----------
    points : (M, 2) or (M, 3)
        Reference points (x, y used).
    resolution : float
        Cell edge [m].
    sigma : float
        Standard deviation of a point's likelihood around the nearest reference point [m];
        beyond ``3 sigma`` the likelihood is 0.
    margin : float
        Extra border around the points' bounding box [m] (scan points outside the grid
        score 0 wherever they fall).
    bounds : (xmin, ymin, xmax, ymax), optional
        Only the reference points inside these bounds (widened by ``3 sigma``) are
        rasterised, and the grid covers just them: a scan's reach around a prediction.

    """

    def __init__(self, points, resolution: float = 0.05, sigma: float = 0.1,
                 margin: float = 1.0, bounds: Optional[Sequence[float]] = None) -> None:
        if not (np.isfinite(resolution) and resolution > 0):
            raise ValueError(f'resolution must be a positive number of metres, got {resolution}')
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError(f'sigma must be a positive number of metres, got {sigma}')
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f'margin must be >= 0 m, got {margin}')
        pts = _xy(points, 'points')
        reach = 3.0 * sigma
        if bounds is not None:
            lo, hi = np.asarray(bounds[:2], float) - reach, np.asarray(bounds[2:], float) + reach
            inside = np.all((pts >= lo) & (pts <= hi), axis=1)
            if not inside.any():
                raise ValueError('no reference point lies within the bounds '
                                 f'{[round(float(b), 3) for b in bounds]}')
            pts = pts[inside]
        self.resolution, self.sigma = float(resolution), float(sigma)
        border = margin + reach + resolution
        self.origin = pts.min(axis=0) - border
        shape = np.ceil((pts.max(axis=0) + border - self.origin) / resolution).astype(int) + 1
        if shape.prod() > 5e7:
            raise ValueError(f'a likelihood grid of {shape[0]} x {shape[1]} cells is too large '
                             f'(resolution {resolution} m over '
                             f'{shape[0] * resolution:.0f} x {shape[1] * resolution:.0f} m)')
        ij = self.cells(pts)
        free = np.ones(tuple(shape), dtype=bool)
        free[ij[:, 0], ij[:, 1]] = False
        d = ndimage.distance_transform_edt(free, sampling=resolution)
        like = np.exp(-0.5 * (d / sigma) ** 2)
        like[d > reach] = 0.0
        self.table = like.astype(np.float32)
        self._coarse = {}

    @property
    def shape(self) -> Tuple[int, int]:
        return self.table.shape

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """Integer (i, j) cell of each (x, y) row (nearest cell centre; not clipped)."""
        return np.floor((np.asarray(xy)[..., :2] - self.origin) / self.resolution
                        + 0.5).astype(np.intp)

    def coarse(self, factor: int) -> np.ndarray:
        """
        Bound table: cell (i, j) holds the fine table's maximum over [i, i+f) x [j, j+f).

        A scan placed at fine offset ``o`` and shifted by any ``a, b`` in ``[0, f)`` scores at
        most what it scores at ``o`` in this table.
        """
        factor = int(factor)
        if factor < 1:
            raise ValueError(f'coarse factor must be >= 1, got {factor}')
        if factor not in self._coarse:
            m = np.pad(self.table, ((0, factor - 1), (0, factor - 1)))
            for axis in (0, 1):              # running maximum over [i, i + f), axis by axis
                n = m.shape[axis] - factor + 1
                out = np.take(m, np.arange(n), axis=axis)
                for a in range(1, factor):
                    np.maximum(out, np.take(m, np.arange(a, a + n), axis=axis), out=out)
                m = out
            self._coarse[factor] = m
        return self._coarse[factor]

    def lookup(self, xy) -> np.ndarray:
        """Likelihood at each (x, y) row; 0 outside the grid."""
        ij = self.cells(np.asarray(xy, dtype=np.float64))
        ok = np.all((ij >= 0) & (ij < np.array(self.shape)), axis=-1)
        out = np.zeros(ij.shape[:-1], dtype=np.float64)
        out[ok] = self.table[ij[ok, 0], ij[ok, 1]]
        return out

    def score(self, T: np.ndarray, points) -> float:
        """Mean likelihood of ``points`` (sensor frame) put at the planar pose ``T``."""
        pts = _xy(points, 'points')
        x, y, th = pose2d(T)
        c, s = np.cos(th), np.sin(th)
        world = pts @ np.array([[c, s], [-s, c]]) + (x, y)
        return float(self.lookup(world).mean())


@dataclass(frozen=True)
class CorrelativeMatch:
    """The best pose of a correlative search and what it took."""

    T: np.ndarray          # 4x4 planar pose of the best lattice point
    score: float           # its mean likelihood (0..1)
    evaluated: int         # fine-resolution poses scored
    exhaustive: int        # fine-resolution poses in the window (what a flat search scores)
    blocks: int            # coarse blocks expanded

    @property
    def pose(self) -> np.ndarray:
        return pose2d(self.T)


def _window(center: float, low: float, high: float, step: float) -> np.ndarray:
    n_lo, n_hi = int(np.ceil(low / step - 1e-9)), int(np.ceil(high / step - 1e-9))
    return center + step * np.arange(-n_lo, n_hi + 1)


def correlative_match(grid: LikelihoodGrid, points, T_guess: np.ndarray,
                      linear_window: float = 0.5, angular_window: float = np.radians(20.0),
                      angular_step: float = np.radians(0.5), coarse_factor: int = 8,
                      max_points: int = 200,
                      extra: Optional[np.ndarray] = None) -> CorrelativeMatch:
    """
    Search the best planar pose of ``points`` in ``grid`` around ``T_guess``.

    Parameters
    ----------
    grid : LikelihoodGrid
        The reference's lookup table.
    points : (N, 2) or (N, 3)
        The scan in the sensor frame.
    T_guess : (4, 4) or (3, 3)
        The prediction (sensor pose in the grid's frame); the window is centred on it.
    linear_window, angular_window : float
        Half-widths of the search in x and y [m] and theta [rad].
    angular_step : float
        Lattice step in theta [rad] (x, y step: the grid's resolution).
    coarse_factor : int
        Fine cells per coarse cell along x and y (1: flat exhaustive search).
    max_points : int
        The scan is thinned by stride to at most this many points for the search.
    extra : (3,), optional
        A second pose (x, y, theta) the window must also contain (e.g. the last pose, so
        that one search covers both "moving as before" and "stopped"); the window then
        spans both, plus the half-widths.

    """
    for name, v in (('linear_window', linear_window), ('angular_window', angular_window)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f'{name} must be a finite number >= 0, got {v}')
    if not (np.isfinite(angular_step) and angular_step > 0):
        raise ValueError(f'angular_step must be a positive angle [rad], got {angular_step}')
    if int(coarse_factor) < 1 or int(max_points) < 1:
        raise ValueError(f'coarse_factor and max_points must be >= 1, got {coarse_factor} and '
                         f'{max_points}')
    pts = _xy(points, 'points')
    if pts.shape[0] > max_points:
        pts = pts[np.linspace(0, pts.shape[0] - 1, int(max_points)).astype(np.intp)]
    g = pose2d(T_guess)
    lo = np.array([linear_window, linear_window, angular_window])
    hi = lo.copy()
    if extra is not None:
        d = np.asarray(extra, dtype=np.float64).reshape(3) - g
        d[2] = np.angle(np.exp(1j * d[2]))
        lo, hi = lo + np.maximum(-d, 0.0), hi + np.maximum(d, 0.0)
    res = grid.resolution
    thetas = _window(g[2], lo[2], hi[2], angular_step)
    f = int(coarse_factor)
    # integer translation offsets, in cells, relative to the guess: [ox0, ox0 + nx)
    ox0, oy0 = -int(np.ceil(lo[0] / res)), -int(np.ceil(lo[1] / res))
    nx, ny = int(np.ceil(hi[0] / res)) - ox0 + 1, int(np.ceil(hi[1] / res)) - oy0 + 1
    kx, ky = -(-nx // f), -(-ny // f)
    # cells of the rotated scan at the guess's translation, per angle: (A, P, 2)
    c, s = np.cos(thetas), np.sin(thetas)
    rx = c[:, None] * pts[None, :, 0] - s[:, None] * pts[None, :, 1] + g[0]
    ry = s[:, None] * pts[None, :, 0] + c[:, None] * pts[None, :, 1] + g[1]
    base = grid.cells(np.stack([rx, ry], axis=-1))
    base[..., 0] += ox0
    base[..., 1] += oy0
    # pad so that every index used lies inside: a table with a zero border
    pad_lo = max(0, -int(base.min()))
    pad_hi = max(0, int(base.max()) + f * (max(kx, ky) + 1) - min(grid.shape)) + 1
    pad = pad_lo + 1
    fine = np.pad(grid.table, (pad, pad_hi))
    bound = np.pad(grid.coarse(f), (pad, pad_hi)) if f > 1 else fine
    base = base + pad
    width = fine.shape[1]
    flat = base[..., 0] * width + base[..., 1]                  # (A, P) flat index
    # coarse bounds of every (angle, block): (A, kx, ky)
    bx = (np.arange(kx) * f * width)[:, None] + (np.arange(ky) * f)[None, :]
    bflat = bound.reshape(-1)
    bounds = bflat[flat[:, None, None, :] + bx[None, :, :, None]].sum(axis=-1)   # (A, kx, ky)
    n = pts.shape[0]
    bounds /= n
    order = np.argsort(bounds, axis=None)[::-1]
    bsorted = bounds.reshape(-1)[order]
    fflat = fine.reshape(-1)
    sub = (np.arange(f) * width)[:, None] + np.arange(f)[None, :]   # (f, f) in-block offsets
    best, best_at, evaluated, expanded = -1.0, None, 0, 0
    batch = 8
    for start in range(0, order.size, batch):
        if bsorted[start] <= best:
            break
        blocks = order[start:start + batch]
        blocks = blocks[bsorted[start:start + batch] > best]
        a, rest = np.divmod(blocks, kx * ky)
        bi, bj = np.divmod(rest, ky)
        # (B, f, f, P) lookups: each block's f x f fine offsets
        idx = (flat[a][:, None, None, :] + (bi * f * width + bj * f)[:, None, None, None]
               + sub[None, :, :, None])
        sc = fflat[idx].sum(axis=-1) / n                           # (B, f, f)
        # offsets beyond the window's edge (the last block may overhang) do not count
        di = bi[:, None, None] * f + np.arange(f)[None, :, None]
        dj = bj[:, None, None] * f + np.arange(f)[None, None, :]
        sc = np.where((di < nx) & (dj < ny), sc, -1.0)
        evaluated += int(blocks.size) * f * f
        expanded += int(blocks.size)
        k = int(np.argmax(sc))
        if sc.reshape(-1)[k] > best:
            b, i, j = np.unravel_index(k, sc.shape)
            best = float(sc[b, i, j])
            best_at = (int(a[b]), int(bi[b]) * f + int(i) + ox0, int(bj[b]) * f + int(j) + oy0)
    a, ix, iy = best_at
    T = matrix2d(g[0] + ix * res, g[1] + iy * res, thetas[a])
    return CorrelativeMatch(T=T, score=max(best, 0.0), evaluated=evaluated,
                            exhaustive=int(thetas.size * nx * ny), blocks=expanded)
