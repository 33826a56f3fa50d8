"""Ground-truth helpers for the shared real data sets (no ROS)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np

from .geometry import invert, make_transform
from .types import FileFormatError, Transform


def _quat_xyzw_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_bun_conf(path) -> Dict[str, Transform]:
    """Scan -> world poses ``T_world_scan`` from a Stanford ``bun.conf``.

    The file's ``bmesh f tx ty tz qx qy qz qw`` lines map a scan point as
    ``p_world = R(q)^T p + t`` (the verified convention of the shared data's PROVENANCE.md;
    the naive ``R(q) p + t`` is wrong for the rotated scans).
    """
    poses: Dict[str, Transform] = {}
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0] != 'bmesh':
            continue
        if len(parts) != 9:
            raise FileFormatError(f'{path}:{lineno}: expected "bmesh FILE tx ty tz qx qy qz qw"')
        t = np.array([float(v) for v in parts[2:5]])
        R = _quat_xyzw_to_matrix(*[float(v) for v in parts[5:9]])
        poses[Path(parts[1]).stem] = make_transform(R.T, t)
    return poses


def bunny_relative(poses: Dict[str, Transform], target: str, source: str) -> Transform:
    """``T_target_source = T_world_target^-1 T_world_source``."""
    return invert(poses[target]) @ poses[source]
