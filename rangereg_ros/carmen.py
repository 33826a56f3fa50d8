"""
CARMEN log files (``.clf``, ``.log``; ``.bz2`` / ``.gz`` / ``.xz``): 2-D laser scans, odometry.

The CARMEN robot navigation toolkit (Montemerlo, Roy and Thrun, IROS 2003) logs one message
per line, ``NAME fields... ipc_timestamp ipc_hostname logger_timestamp``; the public 2-D SLAM
benchmarks (Radish; Kuemmerle et al., "On measuring the accuracy of SLAM algorithms",
Autonomous Robots 2009) ship their logs in it. Read here:

- ``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta`` (front laser; ``RLASER`` the
  rear one): ``n`` ranges [m] over 180 degrees, counter-clockwise from the right. The beam
  angles are read as ``angle_min = -pi/2`` and ``increment = pi / (n - 1)`` for an odd
  count (181, 361: both ends are beams) and ``pi / n`` for an even one (180, 360). ``x y
  theta`` is the laser's pose, ``odom_*`` the robot's, both from wheel odometry.
- ``ROBOTLASER1`` / ``RAWLASER1`` (and the other laser numbers): ``laser_type start_angle
  field_of_view angular_resolution maximum_range accuracy remission_mode n r_1 .. r_n m
  rem_1 .. rem_m`` and, for ROBOTLASER, the laser and robot poses.
- ``ODOM x y theta tv rv accel``.

Readings at or beyond the sensor's maximum range mean "no return" and become ``+inf``
(REP 117). The stamp of a message is its ``ipc_timestamp``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, TextIO, Tuple

import numpy as np

from .core.io import COMPRESSED_SUFFIXES, open_text
from .core.types import FileFormatError

CARMEN_SUFFIXES = ('.clf', '.log', '.carmen')
#: readings at or above this are "no return" when a message names no maximum range (SICK
#: LMS logs write 81.83 or 81.91 m there)
DEFAULT_MAX_RANGE = 80.0


@dataclass
class LaserReading:
    """One 2-D laser scan of a CARMEN log."""

    stamp_s: float
    ranges: np.ndarray                  # (n,) metres, +inf for "no return"
    angle_min: float                    # rad, first beam, counter-clockwise positive
    angle_increment: float              # rad
    max_range: float                    # the sensor's maximum [m]
    laser_pose: Optional[np.ndarray] = None   # (3,) x, y, theta from wheel odometry
    robot_pose: Optional[np.ndarray] = None   # (3,)
    message: str = 'FLASER'

    def points(self) -> np.ndarray:
        """(K, 2) points of the finite readings in the laser frame (x forward, y left)."""
        a = self.angle_min + self.angle_increment * np.arange(self.ranges.shape[0])
        ok = np.isfinite(self.ranges) & (self.ranges > 0.0)
        r, a = self.ranges[ok], a[ok]
        return np.column_stack([r * np.cos(a), r * np.sin(a)])


@dataclass
class CarmenLog:
    """The lasers (by message name) and the odometry of one log."""

    lasers: Dict[str, List[LaserReading]] = field(default_factory=dict)
    odom_stamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    odom_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # x, y, theta
    params: Dict[str, str] = field(default_factory=dict)
    skipped: int = 0                    # malformed lines
    counts: Dict[str, int] = field(default_factory=dict)   # lines per message name

    @property
    def corrected(self) -> bool:
        """
        Tell whether the laser poses are a SLAM estimate rather than wheel odometry.

        GMapping's corrected logs (``*.gfs.log``) write each processed scan with its
        estimated pose and a ``NEFF`` line (the filter's effective sample size). Their ODOM
        lines are corrected too (each scan's estimate is also written as an ODOM line stamped
        0), so such a log has no raw wheel odometry.
        """
        return self.counts.get('NEFF', 0) > 0

    def scans(self, message: Optional[str] = None) -> List[LaserReading]:
        """Return the readings of ``message`` (default: the front laser, see default_laser)."""
        if message is None:
            message = default_laser(self.lasers)
        if message not in self.lasers:
            raise FileFormatError(f'the log has no {message} messages; it has: '
                                  f'{", ".join(sorted(self.lasers)) or "no laser messages"}')
        return self.lasers[message]


def default_laser(lasers: Dict[str, Sequence[LaserReading]]) -> str:
    """Pick the front laser: FLASER, else ROBOTLASER1, else RAWLASER1, else any laser."""
    for name in ('FLASER', 'ROBOTLASER1', 'RAWLASER1'):
        if lasers.get(name):
            return name
    if not lasers:
        raise FileFormatError('the log holds no laser scans (FLASER, ROBOTLASER, RAWLASER)')
    return sorted(lasers)[0]


def is_carmen(path) -> bool:
    """Tell whether ``path`` is a file named like a CARMEN log (.clf, .log; .bz2/.gz too)."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes[-2:]]
    if suffixes and suffixes[-1] in COMPRESSED_SUFFIXES:
        suffixes = suffixes[:-1]
    return p.is_file() and bool(suffixes) and suffixes[-1] in CARMEN_SUFFIXES


def _even_spread(n: int) -> Tuple[float, float]:
    """angle_min, increment of an FLASER/RLASER scan of ``n`` beams over 180 degrees."""
    inc = np.pi / (n - 1) if n % 2 == 1 else np.pi / n
    return -np.pi / 2.0, float(inc)


def _ranges(values: Sequence[str], max_range: float) -> np.ndarray:
    r = np.array(values, dtype=np.float64)
    r[~np.isfinite(r) | (r >= max_range) | (r <= 0.0)] = np.inf
    return r


def _parse_flaser(name: str, f: List[str], stamp: float) -> LaserReading:
    n = int(f[0])
    if n < 2 or len(f) < n + 7:
        raise ValueError(f'{name} with {n} readings needs {n + 7} fields, has {len(f)}')
    a0, inc = _even_spread(n)
    poses = np.array(f[n + 1:n + 7], dtype=np.float64)
    return LaserReading(stamp, _ranges(f[1:n + 1], DEFAULT_MAX_RANGE), a0, inc,
                        DEFAULT_MAX_RANGE, poses[:3], poses[3:], name)


def _parse_robotlaser(name: str, f: List[str], stamp: float) -> LaserReading:
    start, _fov, res, max_range = (float(v) for v in f[1:5])
    n = int(f[7])
    if n < 2 or len(f) < 8 + n + 1:
        raise ValueError(f'{name} with {n} readings is truncated')
    m = int(f[8 + n])
    rest = f[9 + n + m:]
    laser_pose = robot_pose = None
    if name.startswith('ROBOTLASER'):
        if len(rest) < 6:
            raise ValueError(f'{name} lacks the laser and robot poses')
        laser_pose = np.array(rest[0:3], dtype=np.float64)
        robot_pose = np.array(rest[3:6], dtype=np.float64)
    limit = max_range if max_range > 0 else DEFAULT_MAX_RANGE
    return LaserReading(stamp, _ranges(f[8:8 + n], limit), start, res, limit, laser_pose,
                        robot_pose, name)


def _messages(fh: TextIO, counts: Dict[str, int]) -> Iterator[Tuple[str, List[str], float]]:
    for line in fh:
        parts = line.split()
        if not parts or parts[0].startswith('#'):
            continue
        counts[parts[0]] = counts.get(parts[0], 0) + 1
        if len(parts) < 4:          # e.g. GMapping's ``NEFF n_eff`` (no stamps)
            continue
        yield parts[0], parts[1:-3], parts[-3]


def read_carmen(path, messages: Optional[Sequence[str]] = None) -> CarmenLog:
    """
    Read a CARMEN log: every laser message (or only ``messages``) and the ODOM lines.

    Malformed lines are counted in ``skipped`` and otherwise ignored (logs are often cut off
    mid-line); a file with no laser scan at all raises FileFormatError.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f'{path}: no such CARMEN log')
    log = CarmenLog()
    odom_t: List[float] = []
    odom_p: List[List[float]] = []
    wanted = set(messages) if messages else None
    try:
        with open_text(p) as fh:
            for name, f, stamp_text in _messages(fh, log.counts):
                try:
                    if name == 'PARAM' and len(f) >= 1:
                        log.params[f[0]] = ' '.join(f[1:]) if len(f) > 1 else ''
                        continue
                    stamp = float(stamp_text)
                    if name == 'ODOM':
                        odom_p.append([float(v) for v in f[:3]])
                        odom_t.append(stamp)
                        continue
                    if wanted is not None and name not in wanted:
                        continue
                    if name in ('FLASER', 'RLASER'):
                        reading = _parse_flaser(name, f, stamp)
                    elif name.startswith(('ROBOTLASER', 'RAWLASER')):
                        reading = _parse_robotlaser(name, f, stamp)
                    else:
                        continue
                except (ValueError, IndexError):
                    log.skipped += 1
                    continue
                log.lasers.setdefault(name, []).append(reading)
    except (OSError, EOFError) as err:
        raise FileFormatError(f'{path}: cannot read the log ({err})') from None
    if not log.lasers:
        raise FileFormatError(f'{path}: no laser scans (FLASER, RLASER, ROBOTLASER, RAWLASER) '
                              'in this CARMEN log')
    log.odom_stamps = np.array(odom_t, dtype=np.float64)
    log.odom_poses = np.array(odom_p, dtype=np.float64).reshape(-1, 3)
    return log


def monotonic_stamps(stamps) -> Tuple[np.ndarray, int]:
    """
    Repair stamps that do not increase in file order; (stamps, number changed).

    Some logs (the Intel Research Lab log among them) hold stamps a few milliseconds out of
    order and isolated stamps that jump ahead by up to a second, while the lines are in
    acquisition order. Where ``t[i] <= t[i-1]``, the stamp that breaks the order is moved:
    ``t[i-1]`` when it is also ahead of ``t[i+1]`` (it jumped ahead), to halfway between
    ``t[i-2]`` and ``t[i]``; otherwise ``t[i]`` (it fell behind), to halfway between
    ``t[i-1]`` and ``t[i+1]``, or 1 ms past ``t[i-1]`` when that is not possible.
    """
    t = np.asarray(stamps, dtype=np.float64).copy()
    orig = t.copy()
    n = t.shape[0]
    for i in range(1, n):
        if t[i] > t[i - 1]:
            continue
        before = t[i - 2] if i >= 2 else -np.inf
        after = t[i + 1] if i + 1 < n else np.inf
        if t[i - 1] > after and before < t[i]:
            t[i - 1] = 0.5 * (before + t[i]) if np.isfinite(before) else t[i] - 1e-3
        elif t[i - 1] < after and np.isfinite(after):
            t[i] = 0.5 * (t[i - 1] + after)
        else:
            t[i] = t[i - 1] + 1e-3
    return t, int(np.count_nonzero(t != orig))


def pose2d_to_matrix(xytheta) -> np.ndarray:
    """(K, 3) x, y, theta -> (K, 4, 4) planar poses."""
    v = np.asarray(xytheta, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(v[:, 2]), np.sin(v[:, 2])
    T = np.zeros((v.shape[0], 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3] = v[:, 0], v[:, 1]
    return T
