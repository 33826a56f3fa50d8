"""Ground-truth helpers for the shared real data sets (no ROS)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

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
    """
    Scan -> world poses ``T_world_scan`` from a Stanford ``bun.conf``.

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


def shared_data_dir(repo: Optional[Path] = None) -> Path:
    """
    Locate the project's shared real data (``../shared/data`` from the repo root).

    Looked up in order: ``$RANGEREG_DATA``; ``<repo>/../shared/data``; and, for a clone
    made from a local checkout (``git clone /work/main /tmp/x``), the same path beside
    the checkout it was cloned from. The first existing folder wins; otherwise the
    conventional path is returned so that errors name it.
    """
    import os
    import subprocess
    repo = Path(repo) if repo else Path(__file__).resolve().parents[2]
    candidates = []
    if os.environ.get('RANGEREG_DATA'):
        candidates.append(Path(os.environ['RANGEREG_DATA']))
    conventional = repo.parent / 'shared' / 'data'
    candidates.append(conventional)
    try:
        url = subprocess.run(['git', '-C', str(repo), 'config', '--get', 'remote.origin.url'],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        url = ''
    if url and '://' not in url and not url.startswith('git@'):
        candidates.append(Path(url).resolve().parent / 'shared' / 'data')
    for cand in candidates:
        if cand.is_dir():
            return cand
    return conventional
