"""The bounded local voxel map the odometry registers each scan against."""

from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np

from rangereg_ros.core.geometry import LocalFeatures, symmetric_eig3
from rangereg_ros.core.voxel import first_per_voxel
from rangereg_ros.core.voxel_hash import neighbourhood_covariances, VoxelHashGrid

from .config import LocalMapConfig


# columns of VoxelMap's per-point feature rows: normal, curvature, eigenvalues, covariance
_F_NORMAL, _F_CURV, _F_EVALS, _F_COV, _F_WIDTH = slice(0, 3), 3, slice(4, 7), slice(7, 16), 16


class VoxelMap:
    """
    Bounded voxel map of aligned scans (KISS-ICP, Vizzo et al. 2023, Sec. III-C).

    Each voxel keeps its first ``points_per_voxel`` points (points already in the map win,
    so the map is not overwritten by every new scan); points farther than ``max_range``
    from the latest sensor position are dropped, so are points inserted more than
    ``max_travel`` metres of trajectory ago (the sensor positions' path length, when set),
    and beyond ``max_points`` the oldest go.
    The points live in a :class:`~rangereg_ros.core.voxel_hash.VoxelHashGrid` (:attr:`grid`),
    updated in place: a scan's insertion and the evictions cost time in proportion to the
    scan, and the grid answers the registration's nearest-neighbour queries exactly within
    the gate, so no k-d tree is ever rebuilt. Row order is not insertion order (eviction
    fills holes from the end).

    With ``keep_features`` the map also keeps local surface features (normal, curvature,
    neighbourhood covariance and its eigenvalues) per point, computed once, when the point
    enters the map, from its ``feature_k`` nearest map points within two voxel edges
    (:meth:`compute_pending_features`): the plane-like GICP covariances (Segal, Haehnel and
    Thrun 2009, Sec. III.B) of a map point depend only on its neighbourhood, which changes
    little once the point is in the map, so the target is not re-featured every scan.
    (Featuring each point once more two scans later, when following scans have filled its
    neighbourhood, gave no gain: 0.313 vs 0.296 % mean drift over 12 simulated sequences.)
    Points with fewer than three neighbours there stay pending (zero features: an isotropic
    GICP covariance) until some arrive.
    """

    def __init__(self, config: LocalMapConfig, keep_features: bool = False,
                 feature_k: int = 10) -> None:
        self.config = config
        self.keep_features = keep_features
        self.feature_k = int(feature_k)
        self.clear()

    def __len__(self) -> int:
        return len(self.grid)

    @property
    def points(self) -> np.ndarray:
        """Return the map's points in the odom frame, a view valid until the map changes."""
        return self.grid.points

    @property
    def feature_radius(self) -> float:
        """Return the distance [m] within which a map point's feature neighbours are searched."""
        return 2.0 * self.config.voxel_size

    def clear(self) -> None:
        self.grid = VoxelHashGrid(self.config.voxel_size, self.config.points_per_voxel)
        # path length of the sensor positions given to update() [m], and its value at each
        # insertion batch (the grid's birth)
        self.travelled = 0.0
        self._last_origin: Optional[np.ndarray] = None
        self._travel_at = np.zeros(64)      # travelled at batch _travel_first + i
        self._travel_first = 0
        self._feat = np.zeros((0, _F_WIDTH))
        self._pending_rows = np.zeros(0, dtype=bool)
        # lazy featuring: the update count at which a row last had too few neighbours (it is
        # not tried again before the map changes); -1: never
        self._failed_at = np.zeros(0, dtype=np.int64)
        self._updates = 0

    @property
    def _pending(self) -> np.ndarray:
        return self._pending_rows[:len(self)]

    def set_points(self, points: np.ndarray, viewpoint: Optional[np.ndarray] = None) -> None:
        """Replace the content (e.g. after reconfiguring); features are computed anew."""
        self.clear()
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self._insert(p)
        self.compute_pending_features(np.zeros(3) if viewpoint is None else viewpoint)

    def _record_travel(self) -> None:
        """Note the path length at the insertion batch about to be made (grid.inserts)."""
        i = self.grid.inserts - self._travel_first
        if i >= self._travel_at.shape[0]:
            # forget the batches no point in the map is from any more (bounded memory)
            keep = int(self.grid.birth.min()) if len(self) else self.grid.inserts
            keep = max(keep, self._travel_first)
            old = self._travel_at[keep - self._travel_first:i]
            self._travel_at = np.zeros(max(64, 2 * old.shape[0] + 1))
            self._travel_at[:old.shape[0]] = old
            self._travel_first = keep
            i = self.grid.inserts - keep
        self._travel_at[i] = self.travelled

    def _insert(self, new: np.ndarray) -> int:
        if self.config.max_travel > 0.0:
            self._record_travel()
        n0 = len(self)
        accepted = self.grid.insert(new)
        n = len(self)
        if self.keep_features:
            if n > self._feat.shape[0]:
                cap = max(n, 2 * self._feat.shape[0])
                feat = np.zeros((cap, _F_WIDTH))
                feat[:n0] = self._feat[:n0]
                pend = np.zeros(cap, dtype=bool)
                pend[:n0] = self._pending_rows[:n0]
                failed = np.full(cap, -1, dtype=np.int64)
                failed[:n0] = self._failed_at[:n0]
                self._feat, self._pending_rows, self._failed_at = feat, pend, failed
            self._feat[n0:n] = 0.0
            self._pending_rows[n0:n] = True
            self._failed_at[n0:n] = -1
        return int(np.count_nonzero(accepted))

    def update(self, points_odom: np.ndarray, origin: np.ndarray,
               thinned: bool = False) -> Tuple[int, int]:
        """
        Insert aligned points (odom frame) seen from ``origin`` and apply the bounds.

        ``thinned``: the points are already one per (insert_fraction x voxel_size) cell.
        With ``keep_features`` the new points are featured before this returns.
        Returns (points added, points removed).
        """
        cfg = self.config
        self._updates += 1
        origin = np.asarray(origin, dtype=np.float64)
        if self._last_origin is not None:
            self.travelled += float(np.linalg.norm(origin - self._last_origin))
        self._last_origin = origin.copy()
        new = points_odom if thinned else \
            points_odom[first_per_voxel(points_odom, cfg.insert_fraction * cfg.voxel_size)]
        added = self._insert(new)
        d = self.grid.points - origin
        drop = np.einsum('ij,ij->i', d, d) > cfg.max_range ** 2
        if cfg.max_travel > 0.0:
            at = self._travel_at[self.grid.birth - self._travel_first]
            drop |= at < self.travelled - cfg.max_travel
        excess = len(self) - int(np.count_nonzero(drop)) - cfg.max_points
        if excess > 0:                             # the oldest go first
            k = int(np.count_nonzero(drop)) + excess
            birth = np.where(drop, -1, self.grid.birth)
            drop[np.argpartition(birth, k - 1)[:k]] = True
        removed = int(np.count_nonzero(drop))
        if removed:
            donors, holes = self.grid.remove(drop)
            if self.keep_features:
                self._feat[holes] = self._feat[donors]
                self._pending_rows[holes] = self._pending_rows[donors]
                self._failed_at[holes] = self._failed_at[donors]
        if self.keep_features and not cfg.lazy_features:
            self.compute_pending_features(origin)
        return added, removed

    @property
    def num_pending(self) -> int:
        """Points whose features are not computed yet."""
        return int(np.count_nonzero(self._pending)) if self.keep_features else 0

    def features(self) -> Any:
        """Return the per-point features as a core ``LocalFeatures`` viewing the map's arrays."""
        if not self.keep_features:
            raise RuntimeError('this VoxelMap keeps no features (keep_features=False)')
        f = self._feat[:len(self)]
        return LocalFeatures(f[:, _F_NORMAL], f[:, _F_CURV], f[:, _F_COV].reshape(-1, 3, 3),
                             f[:, _F_EVALS])

    def compute_pending_features(self, viewpoint: np.ndarray) -> int:
        """
        PCA features of the pending points from their nearest map points (``feature_k``).

        Normals are oriented towards ``viewpoint`` (the sensor position); curvature is the
        surface variation of Pauly, Gross and Kobbelt 2002. Returns the number of points
        featured.
        """
        if not self.keep_features:
            return 0
        return self._feature_rows(np.flatnonzero(self._pending), viewpoint)

    def ensure_features(self, rows: Optional[np.ndarray] = None) -> int:
        """
        Feature the pending points among ``rows`` (None: every pending point) now.

        The lazy map's hook (``lazy_features``): the registration calls it with the rows it
        is about to read. A point's neighbours are the map points inserted with it or
        before (:attr:`VoxelHashGrid.birth`), as when it was featured at its insertion; only
        the points evicted since are missing (a point that had fewer than three then takes
        every neighbour the map holds when it is next tried). (Taking every neighbour it has
        by the time it is read gave 0.018 against 0.061 % drift on the simulated street, but
        let the floor of test_degeneracy's tunnel wander 19 mm in 24 scans, where the later
        points' poses come from the motion prior.) Normals are oriented towards the latest sensor
        position. A point with fewer than three neighbours is tried again only once the map
        has changed. Returns the number of points featured.
        """
        if not self.keep_features:
            return 0
        pend = self._pending
        if rows is None:
            todo = np.flatnonzero(pend)
        else:
            r = np.asarray(rows).reshape(-1)
            r = r[(r >= 0) & (r < pend.shape[0])]
            r = r[pend[r] & (self._failed_at[r] != self._updates)]
            if r.shape[0] == 0:
                return 0
            todo = np.unique(r)
        view = np.zeros(3) if self._last_origin is None else self._last_origin
        # one that had too few neighbours then takes what the map holds now, as the eager
        # map's next update would have given it
        limit = np.where(self._failed_at[todo] >= 0, -1, self.grid.birth[todo])
        return self._feature_rows(todo, view, limit)

    def _feature_rows(self, rows: np.ndarray, viewpoint: np.ndarray, max_birth: Any = -1
                      ) -> int:
        """
        PCA features of the map points ``rows`` (distinct); see compute_pending_features.

        ``max_birth``: neighbours only from insertions up to it (per row, or one for all).
        """
        if rows.shape[0] == 0:
            return 0
        pts = self.grid.points
        q = pts[rows]
        _, idx = self.grid.knn(q, self.feature_k, self.feature_radius, max_birth)
        cov, cnt = neighbourhood_covariances(pts, idx)
        ok = cnt >= 3
        if not ok.all():
            self._failed_at[rows[~ok]] = self._updates
            rows, q, cov = rows[ok], q[ok], cov[ok]
        if rows.shape[0] == 0:
            return 0
        evals, normals = symmetric_eig3(cov)
        evals = np.clip(evals, 0.0, None)
        flip = np.einsum('ij,ij->i', normals, np.asarray(viewpoint, dtype=float) - q) < 0
        normals[flip] *= -1
        total = evals.sum(axis=1)
        f = self._feat
        f[rows, _F_NORMAL] = normals
        f[rows, _F_CURV] = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 0.0)
        f[rows, _F_EVALS] = evals
        f[rows, _F_COV] = cov.reshape(-1, 9)
        self._pending_rows[rows] = False
        return int(rows.shape[0])
