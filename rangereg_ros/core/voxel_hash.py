"""
A voxel hash grid: a point store with exact gated nearest-neighbour queries, updated in place.

The grid hashes integer voxel coordinates (the spatial hash of Teschner et al., "Optimized
spatial hashing for collision detection of deformable objects", VMV 2003) into an
open-addressing table; each voxel keeps the rows of at most ``per_voxel`` points of a compact
point array. Queries visit only the voxels whose box meets the query ball, so a nearest
neighbour within ``max_distance`` is exact (not the "27 neighbouring voxels" approximation of
KISS-ICP, Vizzo et al. 2023, which misses points when the gate exceeds the voxel edge), and
inserting or removing a scan costs time in proportion to the scan, not to the map: no k-d
tree is rebuilt when the map changes.

Rows are compact (``points[:len(grid)]`` are all valid); removal moves the last rows into the
holes, so row order is not insertion order (the grid keeps a ``birth`` counter per row for
oldest-first eviction). Callers keeping per-row data of their own apply the moves that
:meth:`VoxelHashGrid.remove` returns.

The kernels are compiled by numba and cached on disk (``cache=True``); ``make`` compiles them
once (:func:`warm_up`).
"""

from __future__ import annotations

from typing import Any, Optional, Tuple

import numba
import numpy as np
from scipy.spatial import cKDTree

from .types import Points
from .voxel import voxel_keys

_EMPTY, _USED, _TOMB = 0, 1, 2
_P1, _P2, _P3 = 73856093, 19349669, 83492791      # Teschner et al. 2003's primes


@numba.njit(cache=True, inline='always')
def _hash(i, j, k, mask):
    return ((i * _P1) ^ (j * _P2) ^ (k * _P3)) & mask


@numba.njit(cache=True)
def _find(coords, state, i, j, k, mask):
    """Table slot of voxel (i, j, k), or -1."""
    h = _hash(i, j, k, mask)
    while True:
        s = state[h]
        if s == _EMPTY:
            return -1
        if s == _USED and coords[h, 0] == i and coords[h, 1] == j and coords[h, 2] == k:
            return h
        h = (h + 1) & mask


@numba.njit(cache=True)
def _find_or_add(coords, state, count, i, j, k, mask):
    """Table slot of voxel (i, j, k), added (empty) if absent; (slot, 1 if added else 0)."""
    h = _hash(i, j, k, mask)
    tomb = -1
    while True:
        s = state[h]
        if s == _EMPTY:
            if tomb >= 0:
                h = tomb
            state[h] = _USED
            coords[h, 0], coords[h, 1], coords[h, 2] = i, j, k
            count[h] = 0
            return h, 1
        if s == _TOMB:
            if tomb < 0:
                tomb = h
        elif coords[h, 0] == i and coords[h, 1] == j and coords[h, 2] == k:
            return h, 0
        h = (h + 1) & mask


@numba.njit(cache=True)
def _insert(new, inv_edge, coords, state, count, slots, points, pslot, ppos, birth, n, stamp,
            mask):
    """Append the points of ``new`` whose voxel has room; (accepted mask, new n, voxels added)."""
    per = slots.shape[1]
    accepted = np.zeros(new.shape[0], dtype=np.bool_)
    added = 0
    for r in range(new.shape[0]):
        i = np.int64(np.floor(new[r, 0] * inv_edge))
        j = np.int64(np.floor(new[r, 1] * inv_edge))
        k = np.int64(np.floor(new[r, 2] * inv_edge))
        h, a = _find_or_add(coords, state, count, i, j, k, mask)
        added += a
        c = count[h]
        if c >= per:
            continue
        points[n, 0], points[n, 1], points[n, 2] = new[r, 0], new[r, 1], new[r, 2]
        pslot[n], ppos[n], birth[n] = h, c, stamp
        slots[h, c] = n
        count[h] = c + 1
        accepted[r] = True
        n += 1
    return accepted, n, added


@numba.njit(cache=True)
def _remove(remove, coords, state, count, slots, points, pslot, ppos, birth, n):
    """Drop rows where ``remove``; returns (donor rows, hole rows, voxels emptied)."""
    emptied = 0
    for r in range(n):
        if not remove[r]:
            continue
        h, p = pslot[r], ppos[r]
        last = count[h] - 1
        moved = slots[h, last]
        slots[h, p] = moved
        ppos[moved] = p
        count[h] = last
        if last == 0:
            state[h] = _TOMB
            emptied += 1
    n_keep = n - int(remove[:n].sum())
    holes = np.empty(n - n_keep, dtype=np.int64)
    donors = np.empty(n - n_keep, dtype=np.int64)
    m = 0
    d = n - 1
    for r in range(n_keep):
        if not remove[r]:
            continue
        while remove[d]:
            d -= 1
        holes[m], donors[m] = r, d
        m += 1
        d -= 1
    holes, donors = holes[:m], donors[:m]
    for q in range(m):
        r, s = holes[q], donors[q]
        points[r, 0], points[r, 1], points[r, 2] = points[s, 0], points[s, 1], points[s, 2]
        pslot[r], ppos[r], birth[r] = pslot[s], ppos[s], birth[s]
        slots[pslot[r], ppos[r]] = r
    return donors, holes, emptied


@numba.njit(cache=True)
def _rehash(coords, state, count, slots, new_coords, new_state, new_count, new_slots, pslot,
            new_mask):
    for h in range(state.shape[0]):
        if state[h] != _USED:
            continue
        g, _ = _find_or_add(new_coords, new_state, new_count, coords[h, 0], coords[h, 1],
                            coords[h, 2], new_mask)
        c = count[h]
        new_count[g] = c
        for q in range(c):
            new_slots[g, q] = slots[h, q]
            pslot[slots[h, q]] = g


@numba.njit(cache=True, inline='always')
def _gap(x, lo, edge):
    if x < lo:
        return lo - x
    if x > lo + edge:
        return x - lo - edge
    return 0.0


@numba.njit(cache=True, inline='always')
def _box_gap2(q, i, j, k, edge):
    """Squared distance from q to the box of voxel (i, j, k)."""
    a = _gap(q[0], i * edge, edge)
    b = _gap(q[1], j * edge, edge)
    c = _gap(q[2], k * edge, edge)
    return a * a + b * b + c * c


@numba.njit(cache=True, inline='always')
def _cell(q, offset, inv):
    """Integer voxel coordinates of ``q + offset`` (the same offset on every axis)."""
    return (np.int64(np.floor((q[0] + offset) * inv)), np.int64(np.floor((q[1] + offset) * inv)),
            np.int64(np.floor((q[2] + offset) * inv)))


@numba.njit(cache=True)
def _scan_voxel(q, h, count, slots, points, best, arg, birth, max_birth):
    for p in range(count[h]):
        row = slots[h, p]
        if birth[row] > max_birth:
            continue
        dx = points[row, 0] - q[0]
        dy = points[row, 1] - q[1]
        dz = points[row, 2] - q[2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 <= best:
            best, arg = d2, row
    return best, arg


@numba.njit(cache=True, inline='always')
def _face_gap(q, ci, cj, ck, edge):
    """Distance from q to the nearest face of its own voxel (ci, cj, ck)."""
    g = min(q[0] - ci * edge, (ci + 1) * edge - q[0])
    g = min(g, q[1] - cj * edge, (cj + 1) * edge - q[1])
    return max(min(g, q[2] - ck * edge, (ck + 1) * edge - q[2]), 0.0)


@numba.njit(cache=True, inline='always')
def _ring_slot(q, ci, cj, ck, face, edge, offs, o, bound, coords, state, mask):
    """
    Table slot of the voxel at offset ``o`` from the query's, or -1 (skip it), or -2 (stop).

    -1: no point of it is nearer than ``bound`` (squared) or it is empty; -2: no voxel of
    this ring or a later one can be.
    """
    lb = face + (offs[o, 3] - 1) * edge           # no voxel of this ring is nearer
    if lb > 0.0 and lb * lb > bound:
        return -2
    i, j, k = ci + offs[o, 0], cj + offs[o, 1], ck + offs[o, 2]
    if _box_gap2(q, i, j, k, edge) > bound:
        return -1
    return _find(coords, state, i, j, k, mask)


@numba.njit(cache=True, parallel=True)
def _nearest(queries, radius, edge, offs, coords, state, count, slots, points, mask, birth,
             max_birth):
    n = queries.shape[0]
    dist = np.full(n, np.inf)
    idx = np.full(n, -1, dtype=np.int64)
    r2 = radius * radius
    inv = 1.0 / edge
    for qi in numba.prange(n):
        q = queries[qi]
        best, arg = r2, -1
        ci, cj, ck = _cell(q, 0.0, inv)
        face = _face_gap(q, ci, cj, ck, edge)
        for o in range(offs.shape[0]):
            h = _ring_slot(q, ci, cj, ck, face, edge, offs, o, best, coords, state, mask)
            if h == -2:
                break
            if h >= 0:
                best, arg = _scan_voxel(q, h, count, slots, points, best, arg, birth,
                                        max_birth)
        if arg >= 0:
            dist[qi], idx[qi] = np.sqrt(best), arg
    return dist, idx


@numba.njit(cache=True)
def _scan_voxel_k(q, h, count, slots, points, bd, bi, worst, birth, max_birth):
    """Merge voxel h's points (born by max_birth) into the sorted k best; the new worst."""
    kk = bd.shape[0]
    for p in range(count[h]):
        row = slots[h, p]
        if birth[row] > max_birth:
            continue
        dx = points[row, 0] - q[0]
        dy = points[row, 1] - q[1]
        dz = points[row, 2] - q[2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 > worst:
            continue
        m = kk - 1
        while m > 0 and bd[m - 1] > d2:
            bd[m], bi[m] = bd[m - 1], bi[m - 1]
            m -= 1
        bd[m], bi[m] = d2, row
        if bi[kk - 1] >= 0:
            worst = bd[kk - 1]
    return worst


@numba.njit(cache=True, parallel=True)
def _knn(queries, kk, radius, edge, offs, coords, state, count, slots, points, mask, birth,
         max_birth):
    # max_birth: (n,) per query, or (1,) for all
    n = queries.shape[0]
    dist = np.full((n, kk), np.inf)
    idx = np.full((n, kk), -1, dtype=np.int64)
    inv = 1.0 / edge
    for qi in numba.prange(n):
        q = queries[qi]
        bd = dist[qi]
        bi = idx[qi]
        limit = max_birth[0]
        if max_birth.shape[0] > 1:
            limit = max_birth[qi]
        worst = radius * radius
        ci, cj, ck = _cell(q, 0.0, inv)
        face = _face_gap(q, ci, cj, ck, edge)
        for o in range(offs.shape[0]):
            h = _ring_slot(q, ci, cj, ck, face, edge, offs, o, worst, coords, state, mask)
            if h == -2:
                break
            if h >= 0:
                worst = _scan_voxel_k(q, h, count, slots, points, bd, bi, worst, birth,
                                      limit)
        for m in range(kk):
            if bi[m] >= 0:
                bd[m] = np.sqrt(bd[m])
    return dist, idx


_RINGS = {}


def _ring_offsets(radius: float, edge: float) -> np.ndarray:
    """
    Voxel offsets (di, dj, dk, ring) from a query's own voxel (ring 0), nearest rings first.

    ``ring`` is the Chebyshev distance in voxels; every point of ring r is at least
    (r - 1) edges plus the query's distance to its own voxel's faces away, so a search that
    has found a neighbour nearer than that stops there. The offsets reach
    ceil(radius / edge) voxels, all the voxels a ball of ``radius`` can touch.
    """
    reach = int(np.ceil(radius / edge))
    offs = _RINGS.get(reach)
    if offs is None:
        r = np.arange(-reach, reach + 1)
        d = np.stack(np.meshgrid(r, r, r, indexing='ij'), axis=-1).reshape(-1, 3)
        ring = np.abs(d).max(axis=1)
        order = np.argsort(ring, kind='stable')   # (0, 0, 0) first: the query's own voxel
        offs = np.ascontiguousarray(np.column_stack([d[order], ring[order]]), dtype=np.int64)
        _RINGS[reach] = offs
    return offs


@numba.njit(cache=True)
def neighbourhood_covariances(points, idx):
    """
    Mean-centred covariance of each row's neighbours ``points[idx[i, idx[i] >= 0]]``.

    Returns (covariances (N, 3, 3), neighbour counts (N,)); rows with fewer than one
    neighbour get zeros. One pass per row, without gathering the (N, k, 3) neighbourhoods.
    """
    n, kk = idx.shape
    cov = np.zeros((n, 3, 3))
    cnt = np.zeros(n, dtype=np.int64)
    for i in range(n):
        m = 0
        sx = sy = sz = 0.0
        for a in range(kk):
            r = idx[i, a]
            if r < 0:
                continue
            sx += points[r, 0]
            sy += points[r, 1]
            sz += points[r, 2]
            m += 1
        cnt[i] = m
        if m == 0:
            continue
        mx, my, mz = sx / m, sy / m, sz / m
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for a in range(kk):
            r = idx[i, a]
            if r < 0:
                continue
            dx, dy, dz = points[r, 0] - mx, points[r, 1] - my, points[r, 2] - mz
            c00 += dx * dx
            c01 += dx * dy
            c02 += dx * dz
            c11 += dy * dy
            c12 += dy * dz
            c22 += dz * dz
        cov[i, 0, 0], cov[i, 0, 1], cov[i, 0, 2] = c00 / m, c01 / m, c02 / m
        cov[i, 1, 0], cov[i, 1, 1], cov[i, 1, 2] = c01 / m, c11 / m, c12 / m
        cov[i, 2, 0], cov[i, 2, 1], cov[i, 2, 2] = c02 / m, c12 / m, c22 / m
    return cov, cnt


class VoxelHashGrid:
    """
    Points binned in voxels of edge ``edge`` [m], at most ``per_voxel`` each (first come).

    ``points`` is the compact (N, 3) float64 view of the stored points; :meth:`nearest` and
    :meth:`knn` search them exactly within a radius.
    """

    def __init__(self, edge: float, per_voxel: int, capacity: int = 4096) -> None:
        if not edge > 0:
            raise ValueError(f'voxel edge must be > 0 m, got {edge}')
        if per_voxel < 1:
            raise ValueError(f'per_voxel must be >= 1, got {per_voxel}')
        self.edge = float(edge)
        self.per_voxel = int(per_voxel)
        self._n = 0
        self._voxels = 0
        self._tombs = 0
        self._stamp = 0
        cap = max(16, int(capacity))
        self._points = np.zeros((cap, 3))
        self._pslot = np.zeros(cap, dtype=np.int64)
        self._ppos = np.zeros(cap, dtype=np.int64)
        self._birth = np.zeros(cap, dtype=np.int64)
        self._table(64)

    def _table(self, size: int) -> None:
        self._mask = size - 1
        self._coords = np.zeros((size, 3), dtype=np.int64)
        self._state = np.zeros(size, dtype=np.int8)
        self._count = np.zeros(size, dtype=np.int64)
        self._slots = np.zeros((size, self.per_voxel), dtype=np.int64)

    def __len__(self) -> int:
        return self._n

    @property
    def points(self) -> Points:
        return self._points[:self._n]

    @property
    def birth(self) -> np.ndarray:
        """Return the insertion batch of each row (0, 1, ...; one per :meth:`insert` call)."""
        return self._birth[:self._n]

    @property
    def inserts(self) -> int:
        """Count the :meth:`insert` calls so far (the next batch's ``birth``)."""
        return self._stamp

    @property
    def num_voxels(self) -> int:
        return self._voxels

    def _reserve(self, rows: int, voxels: int) -> None:
        need = self._n + rows
        cap = self._points.shape[0]
        if need > cap:
            cap = max(need, 2 * cap)
            for name in ('_points', '_pslot', '_ppos', '_birth'):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
                new[:self._n] = old[:self._n]
                setattr(self, name, new)
        size = self._mask + 1
        if 2 * (self._voxels + self._tombs + voxels) > size:
            # load <= 3/8 after a rehash, so that a map in its steady state (as many voxels
            # emptied as filled) is rehashed in place when its tombstones pile up: with 1/4
            # the street canyon of bench/node_throughput.py doubled its table after 240 s
            # (+10 MiB) at an unchanged number of voxels
            while 8 * (self._voxels + voxels) > 3 * size:
                size *= 2
            old = (self._coords, self._state, self._count, self._slots)
            self._table(size)
            _rehash(*old, self._coords, self._state, self._count, self._slots, self._pslot,
                    self._mask)
            self._tombs = 0

    def insert(self, points: Points) -> np.ndarray:
        """Store the points whose voxel has room (in the given order); the accepted mask."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(p).all():
            raise ValueError('VoxelHashGrid.insert: non-finite points')
        self._reserve(p.shape[0], p.shape[0])
        accepted, self._n, added = _insert(
            p, 1.0 / self.edge, self._coords, self._state, self._count, self._slots,
            self._points, self._pslot, self._ppos, self._birth, self._n, self._stamp,
            self._mask)
        self._voxels += added
        self._stamp += 1
        return accepted

    def remove(self, mask: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Drop the rows where ``mask`` (length ``len(self)``).

        Returns (donors, holes): row ``donors[i]`` now lives at row ``holes[i]``; apply the same
        moves to per-row data of your own (``data[holes] = data[donors]``), then truncate it
        to the new ``len(self)``.
        """
        m = np.asarray(mask, dtype=bool)
        if m.shape != (self._n,):
            raise ValueError(f'remove mask has shape {m.shape}, need ({self._n},)')
        if not m.any():
            e = np.zeros(0, dtype=np.int64)
            return e, e
        donors, holes, emptied = _remove(m, self._coords, self._state, self._count,
                                         self._slots, self._points, self._pslot, self._ppos,
                                         self._birth, self._n)
        self._n -= int(m.sum())
        self._voxels -= emptied
        self._tombs += emptied
        return donors, holes

    def clear(self) -> None:
        self._n = self._voxels = self._tombs = 0
        self._table(64)

    def nearest(self, queries: Points, max_distance: float, max_birth: int = -1
                ) -> Tuple[np.ndarray, np.ndarray]:
        """
        Distance and row of each query's nearest point within ``max_distance`` (inf, -1).

        ``max_birth`` >= 0 searches only the points inserted by that :meth:`insert` call or
        earlier (:attr:`birth`).
        """
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        r = self._radius(max_distance)
        limit = self._birth_limits(max_birth, 1)[0]
        return _nearest(q, r, self.edge, _ring_offsets(r, self.edge), self._coords,
                        self._state, self._count, self._slots, self._points, self._mask,
                        self._birth, limit)

    def knn(self, queries: Points, k: int, max_distance: float, max_birth: Any = -1
            ) -> Tuple[np.ndarray, np.ndarray]:
        """
        (N, k) distances (ascending) and rows of the k nearest within ``max_distance``.

        ``max_birth`` >= 0: only the points inserted by that :meth:`insert` call or earlier;
        an (N,) array gives each query its own limit (-1: none).
        """
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        r = self._radius(max_distance)
        limit = self._birth_limits(max_birth, q.shape[0])
        return _knn(q, int(k), r, self.edge, _ring_offsets(r, self.edge), self._coords,
                    self._state, self._count, self._slots, self._points, self._mask,
                    self._birth, limit)

    @staticmethod
    def _birth_limits(max_birth: Any, n: int) -> np.ndarray:
        """Return the kernels' birth limits: one or ``n`` (one per query); -1 (none): int64 max."""
        limit = np.atleast_1d(np.asarray(max_birth, dtype=np.int64)).copy()
        if limit.shape[0] not in (1, n):
            raise ValueError(f'max_birth: one limit or one per query, got {limit.shape[0]} '
                             f'for {n} queries')
        limit[limit < 0] = np.iinfo(np.int64).max
        return limit

    def _radius(self, max_distance: float) -> float:
        r = float(max_distance)
        if not r > 0:
            raise ValueError(f'search radius must be > 0 m, got {max_distance}')
        if not np.isfinite(r):
            raise ValueError('a voxel hash grid searches within a finite radius')
        return r


def knn_rows(grid: 'VoxelHashGrid', points: Points, k: int, tree: Any = None) -> np.ndarray:
    """
    Return the (N, k) rows of each of ``points``' k nearest in ``grid`` (a grid of them).

    One search within three voxel edges, exact there (a k-d tree's answer but for the order
    of exact distance ties); the rings stop a row as soon as its k-th neighbour is nearer
    than any unvisited voxel, so a row with k points in its own voxel and the 26 around it
    costs what a one-edge search does. Rows without k neighbours within three edges are
    answered by ``tree`` (a callable returning a k-d tree over ``points``, built only then).
    (Searching one edge first, then three edges for the rows short there, visited the
    short rows' near voxels twice: 4.4 against 3.2 ms on the real car pair's 4,427 samples,
    40 % of them short, 0.91 against 0.59 ms on the outdoor pair's 1,081.)
    """
    _, idx = grid.knn(points, k, 3.0 * grid.edge)
    short = np.flatnonzero(idx[:, -1] < 0)
    if short.size:
        from .geometry import query_workers     # geometry imports this module
        t = tree() if tree is not None else cKDTree(points)
        idx[short] = t.query(points[short], k=k, workers=query_workers(short.size, k))[1]
    return idx


def grid_of(points: Points, edge: float, max_per_voxel: int = 128) -> Optional['VoxelHashGrid']:
    """
    Return a grid of edge ``edge`` holding every one of ``points``.

    None if a voxel would hold more than ``max_per_voxel`` points (a k-d tree serves better).
    """
    _, counts = np.unique(voxel_keys(points, edge), return_counts=True)
    per = int(counts.max()) if counts.size else 1
    if per > max_per_voxel:
        return None
    g = VoxelHashGrid(edge, per, capacity=len(points))
    g.insert(points)
    if len(g) != len(points):             # cannot happen with per = the fullest voxel
        raise RuntimeError('grid_of: the grid dropped points')
    return g


class GridView:
    """
    A grid as of one of its insertions: nearest-neighbour queries see no later points.

    Rows keep their numbering in the grid (removals are seen at once), so ``points`` of a
    target built over this view must be the grid's current :attr:`VoxelHashGrid.points`.
    """

    def __init__(self, grid: VoxelHashGrid, max_birth: int = -1) -> None:
        self.grid = grid
        self.max_birth = int(max_birth)

    def nearest(self, queries: Points, max_distance: float) -> Tuple[np.ndarray, np.ndarray]:
        """Answer as :meth:`VoxelHashGrid.nearest`, for the points up to ``max_birth``."""
        return self.grid.nearest(queries, max_distance, self.max_birth)


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel of this module."""
    g = VoxelHashGrid(1.0, 2, capacity=16)
    g.insert(np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [2.0, 2.0, 2.0], [0.3, 0.3, 0.3]]))
    g.nearest(np.zeros((1, 3)), 1.0)
    g.knn(np.zeros((1, 3)), 2, 1.0)
    g.remove(np.array([True, False, False]))
    neighbourhood_covariances(g.points, np.array([[0, 1], [1, -1]]))
    g.insert(np.random.default_rng(0).uniform(-40, 40, (200, 3)))
