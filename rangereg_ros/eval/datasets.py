"""Ground-truth files of public range-scan data sets (Stanford 3D Scanning Repository)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np

from rangereg_ros.core.geometry import invert, make_transform, quat_to_matrix
from rangereg_ros.core.types import FileFormatError, Transform


def read_bun_conf(path) -> Dict[str, Transform]:
    """
    Scan -> world poses ``T_world_scan`` from a Stanford ``bun.conf``.

    The file's ``bmesh f tx ty tz qx qy qz qw`` lines map a scan point as
    ``p_world = R(q)^T p + t`` (equivalently ``R(q')`` with ``qw`` negated): the file stores
    the inverse rotation, and the naive ``R(q) p + t`` misaligns every scan that is rotated
    against the world frame (the frame of ``bun000``).
    """
    poses: Dict[str, Transform] = {}
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0] != 'bmesh':
            continue
        if len(parts) != 9:
            raise FileFormatError(f'{path}:{lineno}: expected "bmesh FILE tx ty tz qx qy qz qw"')
        t = np.array([float(v) for v in parts[2:5]])
        R = quat_to_matrix([float(v) for v in parts[5:9]])[0]
        poses[Path(parts[1]).stem] = make_transform(R.T, t)
    return poses


def bunny_relative(poses: Dict[str, Transform], target: str, source: str) -> Transform:
    """``T_target_source = T_world_target^-1 T_world_source``."""
    return invert(poses[target]) @ poses[source]
