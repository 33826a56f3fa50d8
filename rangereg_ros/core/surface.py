"""
Differential geometry of sampled surfaces from local quadric fits.

At every point a quadric ``z = a x^2 + b x y + c y^2 + d x + e y + f`` is fitted by least
squares to its k nearest neighbours, expressed in the PCA frame of the neighbourhood
(tangent axes ``e1``, ``e2``, normal ``n0``). From the Monge patch ``X(u, v) = (u, v, z)``
the first fundamental form (E, F, G) and the second (L, M, N) follow at the point
(do Carmo, *Differential Geometry of Curves and Surfaces*, 1976, sec. 3-3, eqs. (4)-(6)):

    E = 1 + z_u^2, F = z_u z_v, G = 1 + z_v^2,
    L = z_uu / W, M = z_uv / W, N = z_vv / W,  W = sqrt(1 + z_u^2 + z_v^2),

and the principal curvatures and directions are the eigen-pairs of ``II v = k I v``.
This is the principal local frame (r1, r2, n) in which Kambhamettu & Goldgof (CVGIP:IU
1994) and Laskov & Kambhamettu (PAMI 2003) write the nonrigid shape relationship: along
lines of curvature the parameterisation is orthogonal (F = 0) and M = 0.

Sign convention: curvatures are positive where the surface bends away from its normal
(a sphere with outward normals has k1 = k2 = +1/R).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .types import FloatArray, Normals, Points


@dataclass
class SurfaceFrames:
    """
    Per-point differential geometry of a sampled surface.

    Attributes
    ----------
    normals, r1, r2 : (N, 3)
        Right-handed principal frame: ``r1`` the direction of the larger curvature ``k1``,
        ``r2 = normals x r1``.
    k1, k2 : (N,)
        Principal curvatures [1/m], ``k1 >= k2``.
    E, F, G : (N,)
        First fundamental form of the fitted Monge patch in the PCA frame at the point.
    fit_rms : (N,)
        RMS residual of the quadric fit [m] (a noise / reliability indicator).

    """

    normals: Normals
    r1: Normals
    r2: Normals
    k1: FloatArray
    k2: FloatArray
    E: FloatArray
    F: FloatArray
    G: FloatArray
    fit_rms: FloatArray

    @property
    def mean_curvature(self) -> FloatArray:
        return 0.5 * (self.k1 + self.k2)

    @property
    def gaussian_curvature(self) -> FloatArray:
        return self.k1 * self.k2

    def __len__(self) -> int:
        return int(self.normals.shape[0])

    def subset(self, idx) -> 'SurfaceFrames':
        return SurfaceFrames(*(getattr(self, f)[idx] for f in (
            'normals', 'r1', 'r2', 'k1', 'k2', 'E', 'F', 'G', 'fit_rms')))


def principal_frames(points: Points, k_neighbors: int = 20,
                     query: Optional[Sequence[int]] = None,
                     tree: Optional[cKDTree] = None,
                     viewpoint: Optional[Sequence[float]] = None,
                     chunk: int = 20000) -> SurfaceFrames:
    """
    Principal frames, curvatures and first fundamental form from k-NN quadric fits.

    Parameters
    ----------
    points : (N, 3) array
        The sampled surface [m].
    k_neighbors : int
        Neighbours per fit (including the point itself), at least 6.
    query : index array, optional
        Compute only at these rows of ``points`` (default: all).
    tree : cKDTree, optional
        A k-d tree over ``points`` to reuse.
    viewpoint : (3,), optional
        Orient normals towards this point; default: away from the centroid of ``points``.
    chunk : int
        Points processed at once (bounds memory to about ``chunk * k * 200`` bytes).

    Returns
    -------
    SurfaceFrames

    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f'Expected `points` to have shape (N, 3), got {pts.shape}')
    k = int(k_neighbors)
    if k < 6:
        raise ValueError(f'k_neighbors must be at least 6 for a quadric fit, got {k}')
    if pts.shape[0] < k:
        raise ValueError(f'need at least k_neighbors={k} points for surface frames, '
                         f'got {pts.shape[0]}')
    if not np.all(np.isfinite(pts)):
        raise ValueError('`points` contains NaN or infinite values')
    tree = tree if tree is not None else cKDTree(pts)
    qidx = np.arange(pts.shape[0]) if query is None else np.asarray(query, dtype=np.intp)
    ref = (np.asarray(viewpoint, dtype=float) if viewpoint is not None else pts.mean(axis=0))
    sign_out = viewpoint is None
    parts = []
    for s in range(0, qidx.shape[0], chunk):
        idx = qidx[s:s + chunk]
        _, nn = tree.query(pts[idx], k=k)
        parts.append(_fit_chunk(pts, idx, nn, ref, sign_out))
    cat = [np.concatenate([p[i] for p in parts]) if parts else np.zeros((0,))
           for i in range(9)]
    return SurfaceFrames(*cat)


def _fit_chunk(pts, idx, nn, ref, sign_out):
    p0 = pts[idx]                                   # (n, 3)
    nb = pts[nn] - p0[:, None, :]                   # (n, k, 3), relative to the point
    cov = np.einsum('nki,nkj->nij', nb - nb.mean(axis=1, keepdims=True),
                    nb - nb.mean(axis=1, keepdims=True))
    _, vec = np.linalg.eigh(cov)                    # ascending eigenvalues
    n0 = vec[:, :, 0]
    to_ref = (p0 - ref) if sign_out else (ref - p0)
    flip = np.einsum('ni,ni->n', n0, to_ref) < 0
    n0[flip] *= -1
    e1 = vec[:, :, 2]
    e2 = np.cross(n0, e1)
    u = np.einsum('nki,ni->nk', nb, e1)
    v = np.einsum('nki,ni->nk', nb, e2)
    w = np.einsum('nki,ni->nk', nb, n0)
    scale = np.sqrt(np.mean(u * u + v * v, axis=1)) + 1e-300   # conditioning
    us, vs = u / scale[:, None], v / scale[:, None]
    A = np.stack([us * us, us * vs, vs * vs, us, vs, np.ones_like(us)], axis=2)
    AtA = np.einsum('nki,nkj->nij', A, A) + 1e-12 * np.eye(6)
    Atb = np.einsum('nki,nk->ni', A, w)
    coef = np.linalg.solve(AtA, Atb[:, :, None])[:, :, 0]
    res = w - np.einsum('nki,ni->nk', A, coef)
    fit_rms = np.sqrt(np.mean(res * res, axis=1))
    a, b, c = coef[:, 0] / scale**2, coef[:, 1] / scale**2, coef[:, 2] / scale**2
    zu, zv = coef[:, 3] / scale, coef[:, 4] / scale
    E, F, G = 1 + zu * zu, zu * zv, 1 + zv * zv
    W = np.sqrt(1 + zu * zu + zv * zv)
    # The surface bends towards +n0 for positive z_uu: curvature w.r.t. the normal is
    # -z_uu / W under the sign convention of the module docstring.
    L, M, N = -2 * a / W, -b / W, -2 * c / W
    det_I = E * G - F * F
    H = (E * N - 2 * F * M + G * L) / (2 * det_I)
    K = (L * N - M * M) / det_I
    disc = np.sqrt(np.maximum(H * H - K, 0.0))
    k1, k2 = H + disc, H - disc
    # Principal direction of k1 in (u, v): null vector of II - k1 I (two candidate rows).
    c1 = np.stack([M - k1 * F, -(L - k1 * E)], axis=1)
    c2 = np.stack([N - k1 * G, -(M - k1 * F)], axis=1)
    dirs = np.where((np.einsum('ni,ni->n', c1, c1) >= np.einsum('ni,ni->n', c2, c2))[:, None],
                    c1, c2)
    umbilic = np.einsum('ni,ni->n', dirs, dirs) < 1e-24
    dirs[umbilic] = (1.0, 0.0)
    Xu = e1 + zu[:, None] * n0
    Xv = e2 + zv[:, None] * n0
    normals = (n0 - zu[:, None] * e1 - zv[:, None] * e2) / W[:, None]
    r1 = dirs[:, :1] * Xu + dirs[:, 1:] * Xv
    r1 -= np.einsum('ni,ni->n', r1, normals)[:, None] * normals
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    r2 = np.cross(normals, r1)
    return normals, r1, r2, k1, k2, E, F, G, fit_rms
