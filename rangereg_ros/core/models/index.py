"""
Exact nearest-primitive search over bounding spheres (used by segment and triangle sets).

Primitives are indexed by their bounding spheres (centre, radius rho) in radius classes, and a
class is searched until its next candidate's centre is farther than ``best + rho_max``, so no
primitive that could be closer is skipped.
"""

from __future__ import annotations

from typing import Callable, Tuple

import numpy as np
from scipy.spatial import cKDTree

from .base import Array


class _PrimitiveIndex:
    """
    Exact nearest-primitive search over bounding spheres, grouped into radius classes.

    A primitive j with bounding sphere (c_j, rho_j) is at least ``|q - c_j| - rho_j`` away,
    so within a class of largest radius R a k-nearest-centre search can stop once the k-th
    centre is farther than ``best + R``; of the k candidates only those whose lower bound is
    below the best distance so far are evaluated exactly.
    """

    def __init__(self, centers: Array, radii: Array) -> None:
        self.n = centers.shape[0]
        self.radii = radii
        med = max(float(np.median(radii)), 1e-300)
        cls = np.floor(2 * np.log2(np.maximum(radii, med) / med)).astype(int)
        self.classes = []
        for c in np.unique(cls):
            members = np.flatnonzero(cls == c)
            self.classes.append((members, cKDTree(centers[members]),
                                 float(radii[members].max())))

    def search(self, q: Array, distance: Callable[[Array, Array], Tuple[Array, Array]]
               ) -> Tuple[Array, Array, Array]:
        """Return (best point (N,3), best squared distance (N,), primitive index (N,))."""
        n = q.shape[0]
        best_d2 = np.full(n, np.inf)
        best_p = np.zeros((n, 3))
        best_i = np.full(n, -1, dtype=np.intp)
        for members, tree, rmax in self.classes:
            m = members.shape[0]
            pending = np.arange(n)
            k_prev, k = 0, min(16, m)
            while pending.size:
                chunk_size = max(1, 4_000_000 // k)
                still = []
                for s in range(0, pending.size, chunk_size):
                    rows = pending[s:s + chunk_size]
                    dd, ii = tree.query(q[rows], k=k)
                    dd = np.asarray(dd).reshape(rows.size, k)
                    ii = np.asarray(ii).reshape(rows.size, k)
                    lo_col = k_prev
                    if k_prev == 0:
                        # the triangle / segment of the nearest centre gives the first bound
                        first_p, first_d2 = distance(q[rows], members[ii[:, 0]])
                        better = first_d2 < best_d2[rows]
                        rb = rows[better]
                        best_d2[rb] = first_d2[better]
                        best_p[rb] = first_p[better]
                        best_i[rb] = members[ii[better, 0]]
                        lo_col = 1
                    prim = members[ii[:, lo_col:]]
                    lower = dd[:, lo_col:] - self.radii[prim]
                    need = (lower <= 0) | (lower * lower < best_d2[rows, None])
                    r, c = np.nonzero(need)
                    if r.size:
                        cand = prim[r, c]
                        p, d2 = distance(q[rows[r]], cand)
                        order = np.lexsort((d2, r))
                        first = np.ones(order.size, dtype=bool)
                        first[1:] = r[order[1:]] != r[order[:-1]]
                        sel = order[first]
                        rr = rows[r[sel]]
                        better = d2[sel] < best_d2[rr]
                        sel, rr = sel[better], rr[better]
                        best_d2[rr] = d2[sel]
                        best_p[rr] = p[sel]
                        best_i[rr] = cand[sel]
                    if k < m:
                        bound = dd[:, -1] - rmax
                        open_ = (bound <= 0) | (bound * bound < best_d2[rows])
                        still.append(rows[open_])
                pending = np.concatenate(still) if still else np.zeros(0, dtype=np.intp)
                k_prev, k = k, min(4 * k, m)
        return best_p, best_d2, best_i
