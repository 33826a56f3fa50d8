"""The bounded local voxel map the odometry registers each scan against."""

from __future__ import annotations

from typing import Any, Tuple

import numpy as np

from rangereg_ros.core.geometry import LocalFeatures, symmetric_eig3
from rangereg_ros.core.voxel import first_per_voxel, rank_in_voxel, voxel_keys

from .config import LocalMapConfig


# columns of VoxelMap's per-point feature rows: normal, curvature, eigenvalues, covariance
_F_NORMAL, _F_CURV, _F_EVALS, _F_COV, _F_WIDTH = slice(0, 3), 3, slice(4, 7), slice(7, 16), 16


class VoxelMap:
    """
    Bounded voxel map of aligned scans (KISS-ICP, Vizzo et al. 2023, Sec. III-C).

    Each voxel keeps its first ``points_per_voxel`` points (points already in the map win,
    so the map is not overwritten by every new scan); points farther than ``max_range``
    from the latest sensor position are dropped, and beyond ``max_points`` the oldest go.
    Points are stored in insertion order.

    With ``keep_features`` the map also keeps local surface features (normal, curvature,
    neighbourhood covariance and its eigenvalues) per point, computed once, when the point
    has entered the map, from its k nearest map points (:meth:`compute_pending_features`),
    so that the registration target is not re-featured every scan: the plane-like GICP
    covariances (Segal, Haehnel and Thrun 2009, Sec. III.B) of a map point depend only on its
    neighbourhood, which changes little once the point is in the map.
    """

    def __init__(self, config: LocalMapConfig, keep_features: bool = False) -> None:
        self.config = config
        self.keep_features = keep_features
        self.clear()

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def clear(self) -> None:
        self.points = np.zeros((0, 3))
        self._keys = np.zeros(0, dtype=np.int64)
        self._feat = np.zeros((0, _F_WIDTH))
        self._pending = np.zeros(0, dtype=bool)

    def set_points(self, points: np.ndarray) -> None:
        """Replace the content (e.g. after reconfiguring); all features become pending."""
        self.clear()
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self._keys = voxel_keys(self.points, self.config.voxel_size)
        if self.keep_features:
            self._feat = np.zeros((self.points.shape[0], _F_WIDTH))
            self._pending = np.ones(self.points.shape[0], dtype=bool)

    def update(self, points_odom: np.ndarray, origin: np.ndarray,
               thinned: bool = False) -> Tuple[int, int]:
        """
        Insert aligned points (odom frame) seen from ``origin`` and apply the bounds.

        ``thinned``: the points are already one per (insert_fraction x voxel_size) cell.
        Returns (points added, points removed).
        """
        cfg = self.config
        new = points_odom if thinned else \
            points_odom[first_per_voxel(points_odom, cfg.insert_fraction * cfg.voxel_size)]
        new_keys = voxel_keys(new, cfg.voxel_size)
        # existing points keep their voxel; new ones fill what is left of points_per_voxel
        uniq, counts = np.unique(self._keys, return_counts=True)
        order = np.argsort(new_keys)
        sk = new_keys[order]
        if uniq.shape[0]:
            pos = np.minimum(np.searchsorted(uniq, sk), uniq.shape[0] - 1)
            have = np.where(uniq[pos] == sk, counts[pos], 0)
        else:
            have = np.zeros(sk.shape[0], dtype=np.int64)
        accept = np.zeros(new.shape[0], dtype=bool)
        accept[order] = have + rank_in_voxel(sk) < cfg.points_per_voxel
        added = int(accept.sum())
        self.points = np.concatenate([self.points, new[accept]])
        self._keys = np.concatenate([self._keys, new_keys[accept]])
        if self.keep_features:
            self._feat = np.concatenate([self._feat, np.zeros((added, _F_WIDTH))])
            self._pending = np.concatenate([self._pending, np.ones(added, dtype=bool)])
        d = self.points - origin
        keep = np.einsum('ij,ij->i', d, d) <= cfg.max_range ** 2
        kept = np.flatnonzero(keep)
        if kept.shape[0] > cfg.max_points:         # the oldest go first
            keep[kept[:-cfg.max_points]] = False
        removed = int(keep.shape[0] - keep.sum())
        if removed:
            self.points, self._keys = self.points[keep], self._keys[keep]
            if self.keep_features:
                self._feat, self._pending = self._feat[keep], self._pending[keep]
        return added, removed

    @property
    def num_pending(self) -> int:
        """Points whose features are not computed yet."""
        return int(np.count_nonzero(self._pending)) if self.keep_features else 0

    def features(self) -> Any:
        """
        Return the per-point features as a core ``LocalFeatures`` viewing the map's arrays.

        Rows of points that entered since the last :meth:`compute_pending_features` are
        zero until that call fills them in place.
        """
        if not self.keep_features:
            raise RuntimeError('this VoxelMap keeps no features (keep_features=False)')
        f = self._feat
        return LocalFeatures(f[:, _F_NORMAL], f[:, _F_CURV], f[:, _F_COV].reshape(-1, 3, 3),
                             f[:, _F_EVALS])

    def compute_pending_features(self, tree: Any, k: int, viewpoint: np.ndarray,
                                 workers: int = 1) -> int:
        """
        PCA features of the pending points from their ``k`` nearest map points.

        ``tree`` is a k-d tree over exactly :attr:`points` (e.g. the one the registration
        target built); normals are oriented towards ``viewpoint`` (the sensor position);
        curvature is the surface variation of Pauly, Gross and Kobbelt 2002. Returns the
        number of points featured.
        """
        rows = np.flatnonzero(self._pending)
        if rows.shape[0] == 0:
            return 0
        k = int(min(k, self.points.shape[0]))
        q = self.points[rows]
        f = self._feat
        if k < 3:
            f[rows] = 0.0
            f[rows, 2] = 1.0
            f[rows, 7::4] = 1e-6
        else:
            _, idx = tree.query(q, k=k, workers=workers)
            nb = self.points[idx.reshape(rows.shape[0], k)]
            d = nb - nb.mean(axis=1, keepdims=True)
            cov = np.matmul(d.transpose(0, 2, 1), d) / k
            evals, normals = symmetric_eig3(cov)
            evals = np.clip(evals, 0.0, None)
            flip = np.einsum('ij,ij->i', normals, np.asarray(viewpoint, dtype=float) - q) < 0
            normals[flip] *= -1
            total = evals.sum(axis=1)
            f[rows, _F_NORMAL] = normals
            f[rows, _F_CURV] = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 0.0)
            f[rows, _F_EVALS] = evals
            f[rows, _F_COV] = cov.reshape(-1, 9)
        self._pending[rows] = False
        return int(rows.shape[0])
