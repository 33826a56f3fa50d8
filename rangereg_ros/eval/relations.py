"""
Relation-based error of a trajectory: the metric of the Freiburg SLAM benchmark (no ROS).

Kuemmerle et al., "On measuring the accuracy of SLAM algorithms", Autonomous Robots 27(4),
2009, Eq. (1)-(2): a trajectory is judged by the relative motions ``delta_ij = x_i^-1 x_j``
between pairs of poses for which a reference motion ``delta*_ij`` is known (their relations
were registered and verified by hand), through the error ``delta_ij (-) delta*_ij =
delta*_ij^-1 delta_ij``, reported as the mean and standard deviation of its translation [m]
and of its rotation [deg] over the relations. Unlike the absolute trajectory error it needs no
global ground truth, and relations between poses close in time ("local" relations) measure
odometry without charging it for the drift that only a loop closure can remove.

Relation files (``intel.relations``, ``fr079.relations``, ... of the benchmark) hold one
relation per line, ``t_i t_j x y z roll pitch yaw`` (seconds; metres; radians, the
benchmark's 2-D relations have z = roll = pitch = 0): the pose of the scan at ``t_j`` in the
frame of the scan at ``t_i``, both the laser's poses. A scan is found by its stamp.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from rangereg_ros.core.geometry import invert, pose_from_xyzrpy
from rangereg_ros.core.io import open_text
from rangereg_ros.core.types import FileFormatError
from rangereg_ros.eval.trajectory import motion_errors

#: relations whose two stamps are at most this far apart [s] are "local" (odometry-sized):
#: the benchmark's Intel and fr079 relations fall in two groups, 95 % under 5 s and the loop
#: closures, hundreds of seconds apart
LOCAL_SPAN_S = 10.0


@dataclass
class Relations:
    """Reference relative motions: ``stamps`` (N, 2) [s] and ``T`` (N, 4, 4) = T_i_j."""

    stamps: np.ndarray
    T: np.ndarray
    path: str = ''

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def span_s(self) -> np.ndarray:
        return np.abs(self.stamps[:, 1] - self.stamps[:, 0])


def read_relations(path) -> Relations:
    """Read a benchmark relation file (``t_i t_j x y z roll pitch yaw`` per line; .xz/.bz2/.gz)."""
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f'{path}: no such relations file')
    rows = []
    with open_text(p) as fh:
        for n, line in enumerate(fh, 1):
            text = line.split('#', 1)[0].strip()
            if not text:
                continue
            fields = text.split()
            try:
                values = [float(v) for v in fields]
            except ValueError:
                values = []
            if len(values) != 8 or not np.all(np.isfinite(values)):
                raise FileFormatError(f'{path}:{n}: a relation is 8 numbers (t_i t_j x y z '
                                      f'roll pitch yaw), got {line.strip()[:60]!r}')
            rows.append(values)
    if not rows:
        raise FileFormatError(f'{path}: no relations in the file')
    a = np.array(rows, dtype=np.float64)
    T = np.stack([pose_from_xyzrpy(r) for r in a[:, 2:]])
    return Relations(a[:, :2].copy(), T, str(p))


def relations_of(stamps, poses, pairs) -> Relations:
    """Relations ``x_i^-1 x_j`` of a reference trajectory over index ``pairs`` (M, 2)."""
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    T = np.einsum('nij,njk->nik', invert(poses[pairs[:, 0]]), poses[pairs[:, 1]])
    return Relations(np.column_stack([stamps[pairs[:, 0]], stamps[pairs[:, 1]]]), T)


def _find(sorted_stamps: np.ndarray, t: np.ndarray, max_diff: float) -> np.ndarray:
    """Index into ``sorted_stamps`` of the stamp nearest each ``t``, -1 if none within."""
    if sorted_stamps.size == 0:
        return np.full(t.shape, -1, dtype=np.int64)
    j = np.clip(np.searchsorted(sorted_stamps, t), 1, max(1, sorted_stamps.size - 1))
    j0 = np.clip(j - 1, 0, sorted_stamps.size - 1)
    j = np.clip(j, 0, sorted_stamps.size - 1)
    pick = np.where(np.abs(sorted_stamps[j0] - t) <= np.abs(sorted_stamps[j] - t), j0, j)
    return np.where(np.abs(sorted_stamps[pick] - t) <= max_diff, pick, -1)


@dataclass
class RelationErrors:
    """Per-relation errors of one trajectory; ``used`` marks the relations that were scored."""

    used: np.ndarray                   # (N,) bool: both stamps found and within the span
    found: np.ndarray                  # (N,) bool: both stamps found
    translation: np.ndarray            # (M,) m, M = used.sum()
    rotation_deg: np.ndarray           # (M,) deg
    max_span_s: Optional[float]

    def summary(self) -> Dict[str, float]:
        """Mean and standard deviation of both errors, as the benchmark's tables give them."""
        t, r = self.translation, self.rotation_deg
        nan = float('nan')
        return {
            'relations': int(self.used.size), 'found': int(self.found.sum()),
            'scored': int(t.size),
            'translation_mean_m': float(t.mean()) if t.size else nan,
            'translation_std_m': float(t.std()) if t.size else nan,
            'rotation_mean_deg': float(r.mean()) if r.size else nan,
            'rotation_std_deg': float(r.std()) if r.size else nan,
            'max_span_s': nan if self.max_span_s is None else float(self.max_span_s),
        }

    def line(self) -> str:
        """One readable line: ``0.021 +- 0.019 m, 0.45 +- 0.40 deg (1372 relations)``."""
        s = self.summary()
        return (f'{s["translation_mean_m"]:.3f} +- {s["translation_std_m"]:.3f} m, '
                f'{s["rotation_mean_deg"]:.2f} +- {s["rotation_std_deg"]:.2f} deg '
                f'({s["scored"]} relations)')


def relation_errors(stamps, poses, relations: Relations, max_diff: float = 1e-3,
                    max_span_s: Optional[float] = LOCAL_SPAN_S) -> RelationErrors:
    """
    Score the trajectory ``poses`` (K, 4, 4) at ``stamps`` (K,) against ``relations``.

    A relation is scored when both its stamps match a pose within ``max_diff`` seconds and
    its stamps are at most ``max_span_s`` apart (None: all). The error of each is
    ``E = delta*^-1 (x_i^-1 x_j)`` (Kuemmerle et al. 2009, Eq. (1)); its translation norm
    and rotation angle are returned.
    """
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if stamps.shape[0] != poses.shape[0]:
        raise ValueError(f'{stamps.shape[0]} stamps for {poses.shape[0]} poses')
    order = np.argsort(stamps, kind='stable')
    s_sorted = stamps[order]
    i = _find(s_sorted, relations.stamps[:, 0], max_diff)
    j = _find(s_sorted, relations.stamps[:, 1], max_diff)
    found = (i >= 0) & (j >= 0)
    used = found.copy()
    if max_span_s is not None:
        used &= relations.span_s <= max_span_s
    a, b = order[i[used]], order[j[used]]
    delta = np.einsum('nij,njk->nik', invert(poses[a]), poses[b])
    te, re = motion_errors(delta, relations.T[used])
    return RelationErrors(used, found, te, np.degrees(re), max_span_s)


def local_and_all(stamps, poses, relations: Relations, max_diff: float = 1e-3,
                  max_span_s: float = LOCAL_SPAN_S) -> Tuple[RelationErrors, RelationErrors]:
    """Score the local relations (span <= ``max_span_s``), then all of them."""
    return (relation_errors(stamps, poses, relations, max_diff, max_span_s),
            relation_errors(stamps, poses, relations, max_diff, None))
