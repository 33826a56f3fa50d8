"""Shared array aliases, value types and the exceptions of the core."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import numpy.typing as npt

Points = npt.NDArray[np.float64]      # (N, 3) metres
Normals = npt.NDArray[np.float64]     # (N, 3) unit vectors
Transform = npt.NDArray[np.float64]   # (4, 4) homogeneous, p_to = T_to_from @ p_from
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]


class ConfigError(ValueError):
    """A configuration names an unknown variant, parameter or an invalid combination."""


class RegistrationError(RuntimeError):
    """A registration cannot be computed (too few pairs, singular system, empty input)."""


class FileFormatError(ValueError):
    """A file cannot be read: unknown format, malformed header or truncated data."""


@dataclass
class Correspondences:
    """
    Pairs between sampled source points and the target.

    ``source_idx`` indexes the (sampled) source cloud; ``target_points`` and
    ``target_normals`` are the matched target locations (for a point set the target
    points themselves, for a mesh or analytic model the exact closest surface points);
    ``target_idx`` is the target point or primitive index (-1 when none applies).
    ``distances`` are unsquared Euclidean distances in metres.
    """

    source_idx: IntArray
    target_idx: IntArray
    source_points: Points
    target_points: Points
    distances: FloatArray
    source_normals: Optional[Normals] = None
    target_normals: Optional[Normals] = None
    source_cov: Optional[FloatArray] = None     # (K, 3, 3), plane_to_plane only
    target_cov: Optional[FloatArray] = None

    def __len__(self) -> int:
        return int(self.source_idx.shape[0])

    def subset(self, mask_or_idx) -> 'Correspondences':
        """Return the correspondences selected by a boolean mask or an index array."""
        def take(a):
            return None if a is None else a[mask_or_idx]
        return Correspondences(
            source_idx=self.source_idx[mask_or_idx], target_idx=self.target_idx[mask_or_idx],
            source_points=self.source_points[mask_or_idx],
            target_points=self.target_points[mask_or_idx],
            distances=self.distances[mask_or_idx],
            source_normals=take(self.source_normals), target_normals=take(self.target_normals),
            source_cov=take(self.source_cov), target_cov=take(self.target_cov))


def as_points(array, name: str = 'points', allow_2d: bool = True) -> Points:
    """Validate an (N, 3) or (N, 2) array and return it as float64 (N, 3)."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in ((2, 3) if allow_2d else (3,)):
        want = '(N, 3) or (N, 2)' if allow_2d else '(N, 3)'
        raise ValueError(f'Expected `{name}` to have shape {want}, got {a.shape}')
    if a.shape[1] == 2:
        a = np.hstack([a, np.zeros((a.shape[0], 1))])
    return a
