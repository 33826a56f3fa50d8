"""
The interface every registration target implements, and the helpers the families share.

A :class:`Model` answers ``closest_points(query)`` with a :class:`ClosestPoints`; the
private helpers here (row-wise dot products, unit vectors, 2D-to-3D padding, argument
checks, frames from an axis or a rotation) are used by more than one model family.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ..geometry import so3_exp

Array = np.ndarray


@dataclass
class ClosestPoints:
    """
    Answer of :meth:`Model.closest_points` for N queries.

    ``normals`` are unit surface normals at the closest points; for 2D models the in-plane
    normal, for 3D curves the unit vector from the closest point towards the query (zero on the
    curve). ``index`` is the point / segment / triangle index, -1 for analytic models.
    ``params`` holds the curve / surface parameters of the closest points for parametric models.
    """

    points: Array
    normals: Array
    distances: Array
    index: Array
    params: Optional[Array] = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _dot(a: Array, b: Array) -> Array:
    return np.einsum('...i,...i->...', a, b)


def _unit(v: Array) -> Tuple[Array, Array]:
    n = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid='ignore', divide='ignore'):
        u = np.where(n[..., None] > 0, v / n[..., None], 0.0)
    return u, n


def _towards(q: Array, p: Array, scale: float) -> Array:
    """
    Return unit vectors from p to q.

    They are zero where q lies on the model (within 1e-12 of its size).
    """
    u, n = _unit(q - p)
    u[n <= 1e-12 * scale] = 0.0
    return u


def _pad3(a: Array) -> Array:
    if a.shape[-1] == 3:
        return a
    out = np.zeros(a.shape[:-1] + (3,))
    out[..., :a.shape[-1]] = a
    return out


def _coordinates(value, name: str, rows: str, min_rows: int) -> Array:
    """Validate (M, 2) or (M, 3) finite coordinates with M >= ``min_rows``; float64."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (2, 3) or a.shape[0] < min_rows:
        least = f'{rows} > 0' if min_rows == 1 else f'{rows} >= {min_rows}'
        raise ValueError(f'Expected `{name}` to have shape ({rows}, 3) or ({rows}, 2), '
                         f'{least}, got {a.shape}')
    if not np.all(np.isfinite(a)):
        raise ValueError(f'`{name}` contains NaN or infinite coordinates')
    return a


def _vec(value, n: int, name: str) -> Array:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size == 1 and n > 1:
        a = np.repeat(a, n)
    if a.size != n or not np.all(np.isfinite(a)):
        raise ValueError(f'Expected `{name}` to be {n} finite numbers, got {value!r}')
    return a


class Model:
    """A registration target that answers exact closest-point queries."""

    dim: int = 3

    def closest_points(self, query: Array) -> ClosestPoints:
        """Closest model points to ``query`` (N, 3) (or (N, 2) for 2D models)."""
        raise NotImplementedError

    def sample_points(self, spacing: float) -> Array:
        """Roughly uniform samples on the model about ``spacing`` metres apart, (M, 3)."""
        raise NotImplementedError

    def bounds(self) -> Tuple[Array, Array]:
        """Axis-aligned bounding box (min (3,), max (3,)) of the model (z = 0 for 2D)."""
        raise NotImplementedError

    # -- helpers -------------------------------------------------------------------------
    def _query(self, query) -> Array:
        """Validate a query and return it as float64 (N, 3)."""
        q = np.asarray(query, dtype=np.float64)
        if q.ndim == 1 and q.shape[0] in (2, 3):
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] not in ((2, 3) if self.dim == 2 else (3,)):
            want = '(N, 3) or (N, 2)' if self.dim == 2 else '(N, 3)'
            raise ValueError(f'Expected `query` to have shape {want}, got {q.shape}')
        if not np.all(np.isfinite(q)):
            raise ValueError('`query` contains NaN or infinite coordinates')
        return _pad3(q)

    @staticmethod
    def _check_spacing(spacing: float) -> float:
        s = float(spacing)
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f'Expected `spacing` > 0, got {spacing!r}')
        return s

    def __repr__(self) -> str:
        lo, hi = self.bounds()
        return f'{type(self).__name__}(dim={self.dim}, bounds={lo.round(4)}..{hi.round(4)})'


def _frame_from_axis(axis) -> Array:
    """Right-handed rotation whose third column is the unit ``axis``."""
    a = _vec(axis, 3, 'axis')
    n = np.linalg.norm(a)
    if n == 0:
        raise ValueError('`axis` / `normal` must be non-zero')
    e3 = a / n
    helper = np.array([1.0, 0, 0]) if abs(e3[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, e3)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(e3, e1), e3], axis=1)


def _rotation(rotation=None, rotvec=None) -> Array:
    if rotation is not None:
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise ValueError('`rotation` must be a 3x3 rotation matrix')
        return R
    if rotvec is not None:
        return so3_exp(_vec(rotvec, 3, 'rotvec'))
    return np.eye(3)


def _rotation_2d(angle: float) -> Array:
    """Rotation of the plane by ``angle`` radians (counter-clockwise)."""
    ca, sa = np.cos(angle), np.sin(angle)
    return np.array([[ca, -sa], [sa, ca]])


def _radii(value, n: int, kind: str) -> Array:
    """``n`` semi-axes, finite and > 0; ``kind`` names the shape in the error."""
    a = _vec(value, n, 'radii')
    if np.any(a <= 0):
        raise ValueError(f'{kind} radii must be > 0, got {a}')
    return a


def _positive(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f'`{name}` must be a positive number, got {value!r}')
    return v
