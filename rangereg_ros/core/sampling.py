"""
Stage 1 of Rusinkiewicz-Levoy (2001): selecting the points that take part.

Every sampler maps a cloud (points, optional normals) to the indices it keeps; ``scale``
is the coarse-to-fine schedule's multiplier of metric sizes (voxel edge). What the ICP
loop must do around a sampler is declared on :class:`Sampler`, not inferred from names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .registry import check_range, Registry
from .types import IntArray, Normals, Points
from .voxel import voxel_downsample, voxel_size_for_count

AUTOMATIC_VOXELS = 8000   # occupied voxels that define the automatic resolution


class Sampler:
    """
    A sampling variant: the stage's interface and the defaults of its capabilities.

    A variant's dataclass fields are its parameters; its class attributes declare what
    the ICP loop must do around it:

    - ``needs_normals``: selection reads normals (estimated from the full cloud when none
      are given).
    - ``dense``: the kept points form a regular cloud, so their local features are computed
      from them (as small_gicp does); otherwise the features come from the full cloud,
      because sparse samples leave irregular neighbourhoods.
    - ``hierarchical``: a coarser level may be sampled from the finer level's kept points
      (a voxel pyramid, built finest first).
    """

    name: str
    needs_normals = False
    dense = False
    hierarchical = False

    def __post_init__(self) -> None:
        check_range(f'sampling.{self.name}', self)

    def __call__(self, points: Points, normals: Optional[Normals] = None,
                 scale: float = 1.0, resolution: float = 0.0) -> IntArray:
        raise NotImplementedError

    def fixed_resolution(self) -> float:
        """Return the registration length scale [m] this sampler fixes; 0 = automatic."""
        return 0.0

    def automatic_resolution(self, points: Points) -> float:
        """Return the voxel edge [m] at which ``points`` occupy about 8000 voxels (0: fewer)."""
        return voxel_size_for_count(points, AUTOMATIC_VOXELS)

    def spacing(self, scale: float = 1.0, resolution: float = 0.0) -> float:
        """Return the least spacing [m] of the kept points, about; 0 = not known."""
        return 0.0


SAMPLERS: Registry[Sampler] = Registry('sampling')


@SAMPLERS.register('all')
@dataclass(frozen=True)
class AllSampler(Sampler):
    """Keep every point (Besl and McKay 1992)."""

    dense = True

    def __call__(self, points, normals=None, scale=1.0, resolution=0.0):
        return np.arange(points.shape[0])


@SAMPLERS.register('uniform')
@dataclass(frozen=True)
class UniformSampler(Sampler):
    """Every ``step``-th point in input order (Turk and Levoy 1994)."""

    step: int = field(default=4, metadata={'doc': 'keep every step-th point', 'range': (1, None)})

    def __call__(self, points, normals=None, scale=1.0, resolution=0.0):
        step = max(1, int(round(self.step * scale)))
        return np.arange(0, points.shape[0], step)


@SAMPLERS.register('random')
@dataclass(frozen=True)
class RandomSampler(Sampler):
    """A seeded random subset of ``ratio`` of the points (Masuda and Yokoya 1996)."""

    ratio: float = field(default=0.25, metadata={'doc': 'fraction kept', 'range': (0.0, 1.0)})
    seed: int = field(default=0, metadata={'doc': 'random seed (deterministic sampling)'})

    def __call__(self, points, normals=None, scale=1.0, resolution=0.0):
        n = points.shape[0]
        m = max(1, int(round(n * min(1.0, self.ratio / scale))))
        rng = np.random.default_rng(self.seed)
        return np.sort(rng.choice(n, size=min(m, n), replace=False))


@SAMPLERS.register('voxel')
@dataclass(frozen=True)
class VoxelSampler(Sampler):
    """
    One point per voxel (the point nearest the voxel centroid).

    ``voxel_size`` 0 (the default) picks the edge from the target so that about
    ``target_points`` voxels are occupied, which suits a 15 cm bunny and a 100 m LiDAR
    scan alike; the registration's resolution is then that edge.
    """

    voxel_size: float = field(default=0.0, metadata={
        'doc': 'voxel edge [m], scaled by schedule.scales; 0 = automatic', 'range': (0.0, None)})
    target_points: int = field(default=AUTOMATIC_VOXELS, metadata={
        'doc': 'automatic voxel size: about this many occupied voxels (raise for sparse '
               'outdoor scans, e.g. 20000)', 'range': (10, None)})
    dense = True
    hierarchical = True

    def __call__(self, points, normals=None, scale=1.0, resolution=0.0):
        return voxel_downsample(points, self.spacing(scale, resolution))

    def fixed_resolution(self):
        return float(self.voxel_size)

    def spacing(self, scale=1.0, resolution=0.0):
        return (self.voxel_size or resolution) * scale

    def automatic_resolution(self, points):
        return voxel_size_for_count(points, self.target_points)


@SAMPLERS.register('normal_space')
@dataclass(frozen=True)
class NormalSpaceSampler(Sampler):
    """
    Normal-space sampling: spread samples evenly over buckets of normal direction.

    Rusinkiewicz and Levoy 2001, Sec. 3: points are bucketed by the angular position of
    their normal and the samples are drawn round-robin from the buckets, so that small
    features whose normals are rare still constrain the alignment.
    """

    num_samples: int = field(default=2000, metadata={'doc': 'points kept', 'range': (1, None)})
    bins: int = field(default=12, metadata={'doc': 'buckets per angular axis', 'range': (2, 360)})
    seed: int = field(default=0, metadata={'doc': 'random seed'})
    needs_normals = True

    def __call__(self, points, normals=None, scale=1.0, resolution=0.0):
        n = points.shape[0]
        m = min(n, max(1, int(round(self.num_samples / scale**2))))
        if normals is None or m >= n:
            return np.arange(n)
        # Buckets in (polar, azimuth) of the normal, sign-folded so n and -n share a bucket.
        nz = np.where(normals[:, 2:3] < 0, -normals, normals)
        theta = np.arccos(np.clip(nz[:, 2], -1, 1))
        phi = np.arctan2(nz[:, 1], nz[:, 0])
        b = self.bins
        key = (np.minimum((theta / (np.pi / 2) * b).astype(int), b - 1) * (2 * b)
               + np.minimum(((phi + np.pi) / (2 * np.pi) * 2 * b).astype(int), 2 * b - 1))
        rng = np.random.default_rng(self.seed)
        perm = rng.permutation(n)
        key_p = key[perm]
        order = np.argsort(key_p, kind='stable')
        sorted_keys = key_p[order]
        starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
        rank = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
        # Round-robin over buckets = take points in order of their rank within the bucket.
        pick = order[np.lexsort((sorted_keys, rank))[:m]]
        return np.sort(perm[pick])


@SAMPLERS.register('covariance')
@dataclass(frozen=True)
class CovarianceSampler(Sampler):
    """
    Stable sampling for point-to-plane ICP (Gelfand, Ikemoto, Rusinkiewicz, Levoy 2003).

    Each point contributes the constraint ``v = [p x n, n]`` (Sec. 3, Eq. 5). Points are
    chosen greedily so that the six eigen-directions of ``C = sum v v^T`` are constrained
    as equally as possible (Sec. 4): the least-constrained direction picks the next point.
    """

    num_samples: int = field(default=2000, metadata={'doc': 'points kept', 'range': (1, None)})
    needs_normals = True

    def __call__(self, points, normals=None, scale=1.0, resolution=0.0):
        n = points.shape[0]
        m = min(n, max(6, int(round(self.num_samples / scale**2))))
        if normals is None or m >= n:
            return np.arange(n)
        c = points - points.mean(axis=0)
        L = np.sqrt(np.mean(np.einsum('ij,ij->i', c, c))) or 1.0
        v = np.hstack([np.cross(c / L, normals), normals])      # (N, 6), scale-free
        _, vecs = np.linalg.eigh(v.T @ v)
        proj = v @ vecs                                          # (N, 6)
        contrib = proj ** 2
        ranked = [np.argsort(-np.abs(proj[:, k])) for k in range(6)]
        ptr = [0] * 6
        used = np.zeros(n, dtype=bool)
        total = np.zeros(6)
        chosen = []
        while len(chosen) < m:
            k = int(np.argmin(total))
            r = ranked[k]
            while ptr[k] < n and used[r[ptr[k]]]:
                ptr[k] += 1
            if ptr[k] >= n:
                total[k] = np.inf
                if np.all(np.isinf(total)):
                    break
                continue
            i = r[ptr[k]]
            used[i] = True
            chosen.append(i)
            total += contrib[i]
        return np.sort(np.asarray(chosen, dtype=np.intp))
