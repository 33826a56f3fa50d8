"""Point sets (Besl & McKay 1992, Sec. III.A, Eq. 2): closest point by k-d tree."""

from __future__ import annotations

from typing import Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import estimate_features
from ..voxel import voxel_downsample
from .base import _coordinates, _pad3, _unit, Array, ClosestPoints, Model


class PointSet(Model):
    """
    A point set (Besl & McKay Sec. III.A): closest point by k-d tree.

    Normals are the given ones or, if none are given, PCA normals of the 15 nearest
    neighbours (estimated on first use).
    """

    def __init__(self, points, normals=None) -> None:
        p = _coordinates(points, 'points', 'N', 1)
        self.dim = p.shape[1]
        self.points = _pad3(p)
        self._normals = None
        if normals is not None:
            n = np.asarray(normals, dtype=np.float64)
            if n.shape[0] != p.shape[0] or n.ndim != 2 or n.shape[1] not in (2, 3):
                raise ValueError(f'Expected `normals` to have shape {p.shape}, got {n.shape}')
            self._normals = _unit(_pad3(n))[0]
        self.tree = cKDTree(self.points)

    @property
    def normals(self) -> Array:
        if self._normals is None:
            if self.dim == 2:
                self._normals = _pca_normals_2d(self.points, self.tree)
            else:
                self._normals = estimate_features(self.points, k=15, tree=self.tree).normals
        return self._normals

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def closest_points(self, query) -> ClosestPoints:
        q = self._query(query)
        d, i = self.tree.query(q, k=1)
        i = np.asarray(i, dtype=np.intp)
        return ClosestPoints(self.points[i].copy(), self.normals[i].copy(), np.asarray(d), i)

    def sample_points(self, spacing: float) -> Array:
        return self.points[voxel_downsample(self.points, self._check_spacing(spacing))].copy()

    def bounds(self) -> Tuple[Array, Array]:
        return self.points.min(axis=0), self.points.max(axis=0)


def _pca_normals_2d(points: Array, tree: cKDTree, k: int = 8) -> Array:
    n = points.shape[0]
    out = np.zeros((n, 3))
    if n < 2:
        out[:, 1] = 1.0
        return out
    _, idx = tree.query(points, k=min(k, n))
    nb = points[idx][..., :2]
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum('nki,nkj->nij', d, d)
    _, vecs = np.linalg.eigh(cov)
    out[:, :2] = vecs[:, :, 0]
    return out
