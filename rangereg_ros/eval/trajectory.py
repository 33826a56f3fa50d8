"""
Trajectory files (TUM, KITTI) and odometry error metrics (no ROS).

Metrics:

- ATE, the absolute trajectory error: RMSE of position differences after the least-squares
  rigid alignment of the estimate to the ground truth (Umeyama 1991, Eqs. (34)-(42) without
  scale; Sturm et al. 2012, Eq. (4)), and without any alignment.
- RPE, the relative pose error (Sturm et al. 2012, Eqs. (1)-(3)):
  ``E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` over pairs one frame apart (per frame) and over
  pairs ``delta_m`` metres of travelled ground-truth distance apart (per metre, divided by
  the actual distance).
- KITTI drift (Geiger et al. 2012, the odometry devkit): over all sub-sequences of length
  100, 200, ..., 800 m starting every 10 frames, the translational error in percent of the
  length and the rotational error in degrees per 100 m. A trajectory shorter than 100 m has
  no such segment; then eight shorter lengths (10 % ... 80 % of its length) are used and the
  result says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from rangereg_ros.core.geometry import invert, matrix_to_quat, quat_to_matrix, rotation_angle
from rangereg_ros.core.types import FileFormatError

KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


@dataclass
class Trajectory:
    """
    Stamped poses: ``stamps`` (K,) seconds (None for KITTI files), ``poses`` (K, 4, 4).

    ``poses[k]`` is ``T_world_sensor`` at ``stamps[k]``.
    """

    poses: np.ndarray
    stamps: Optional[np.ndarray] = None
    path: str = ''

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=float).reshape(-1, 4, 4)
        if self.stamps is not None:
            self.stamps = np.asarray(self.stamps, dtype=float).reshape(-1)
            if self.stamps.shape[0] != self.poses.shape[0]:
                raise ValueError(f'{self.stamps.shape[0]} stamps for {self.poses.shape[0]} '
                                 'poses')

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def length(self) -> float:
        """Travelled distance (m), the sum of position steps."""
        return float(path_distances(self.poses)[-1]) if len(self) else 0.0


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------

def _numbers(path: Path, expected: Tuple[int, ...], what: str) -> Tuple[np.ndarray, List[int]]:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise FileFormatError(f'{path}: not a text {what} file') from None
    rows, lines = [], []
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.split('#', 1)[0].strip()
        if not s:
            continue
        parts = s.replace(',', ' ').split()
        if len(parts) not in expected:
            raise FileFormatError(
                f'{path}:{no}: expected {" or ".join(map(str, expected))} numbers for a '
                f'{what} line, got {len(parts)}: {line.strip()[:60]!r}')
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise FileFormatError(f'{path}:{no}: {bad!r} is not a number') from None
        if not np.all(np.isfinite(vals)):
            raise FileFormatError(f'{path}:{no}: non-finite value in {line.strip()[:60]!r}')
        rows.append(vals)
        lines.append(no)
    if not rows:
        raise FileFormatError(f'{path}: no poses in the file')
    return np.array(rows, dtype=float), lines


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def read_tum(path) -> Trajectory:
    """Read a TUM file: ``stamp tx ty tz qx qy qz qw`` per line, ``#`` comments."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(2, 'No such file', str(p))
    data, lines = _numbers(p, (8,), 'TUM')
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    bad = np.flatnonzero(norms < 1e-6)
    if bad.size:
        raise FileFormatError(f'{p}:{lines[bad[0]]}: zero quaternion')
    T = np.tile(np.eye(4), (data.shape[0], 1, 1))
    T[:, :3, :3] = quat_to_matrix(data[:, 4:8])
    T[:, :3, 3] = data[:, 1:4]
    return Trajectory(T, data[:, 0], str(p))


def read_kitti(path, stamps=None) -> Trajectory:
    """Read a KITTI pose file: 12 numbers per line, the row-major 3x4 ``[R | t]``."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(2, 'No such file', str(p))
    data, lines = _numbers(p, (12,), 'KITTI')
    T = np.tile(np.eye(4), (data.shape[0], 1, 1))
    T[:, :3, :] = data.reshape(-1, 3, 4)
    dets = np.linalg.det(T[:, :3, :3])
    bad = np.flatnonzero(np.abs(dets - 1.0) > 1e-2)
    if bad.size:
        raise FileFormatError(f'{p}:{lines[bad[0]]}: rotation is not orthonormal '
                              f'(det {dets[bad[0]]:.4f})')
    return Trajectory(T, stamps, str(p))


def read_trajectory(path, fmt: Optional[str] = None) -> Trajectory:
    """Read TUM or KITTI, by ``fmt`` or by the number of columns of the first pose line."""
    p = Path(path)
    if fmt is None:
        if not p.is_file():
            raise FileNotFoundError(2, 'No such file', str(p))
        try:
            text = p.read_text()
        except UnicodeDecodeError:
            raise FileFormatError(f'{p}: not a text trajectory file') from None
        for line in text.splitlines():
            s = line.split('#', 1)[0].strip()
            if s:
                n = len(s.replace(',', ' ').split())
                fmt = 'kitti' if n == 12 else 'tum'
                break
        else:
            raise FileFormatError(f'{p}: no poses in the file')
    if fmt == 'tum':
        return read_tum(p)
    if fmt == 'kitti':
        return read_kitti(p)
    raise ValueError(f'unknown trajectory format {fmt!r} (tum or kitti)')


def write_tum(path, stamps: Sequence[float], poses: np.ndarray) -> None:
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    q = matrix_to_quat(poses[:, :3, :3])
    with open(path, 'w') as fh:
        fh.write('# timestamp tx ty tz qx qy qz qw\n')
        for t, T, qq in zip(stamps, poses, q):
            fh.write(f'{t:.9f} ' + ' '.join(f'{v:.9g}' for v in T[:3, 3]) + ' '
                     + ' '.join(f'{v:.9g}' for v in qq) + '\n')


def write_kitti(path, poses: np.ndarray) -> None:
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    with open(path, 'w') as fh:
        for T in poses:
            fh.write(' '.join(f'{v:.9g}' for v in T[:3, :].reshape(-1)) + '\n')


def write_trajectory(path, stamps: Sequence[float], poses: np.ndarray, fmt: str = 'tum'
                     ) -> None:
    if fmt == 'tum':
        write_tum(path, stamps, poses)
    elif fmt == 'kitti':
        write_kitti(path, poses)
    else:
        raise ValueError(f'unknown trajectory format {fmt!r} (tum or kitti)')


# --------------------------------------------------------------------------------------------
# Association and alignment
# --------------------------------------------------------------------------------------------

def associate(est: Trajectory, gt: Trajectory, max_diff: float = 0.02
              ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Index pairs (i_est, i_gt) matched by time stamp.

    Each estimate takes the nearest ground-truth stamp within ``max_diff`` seconds; matches
    are one-to-one (closest pairs first, as TUM's associate.py). Without stamps on either
    side (KITTI files), poses pair by index and the lengths must agree.
    """
    if est.stamps is None or gt.stamps is None:
        if len(est) != len(gt):
            raise ValueError(f'trajectories without time stamps must have equal lengths; '
                             f'estimate has {len(est)} poses, ground truth {len(gt)}')
        idx = np.arange(len(est))
        return idx, idx
    order = np.argsort(gt.stamps)
    g = gt.stamps[order]
    pos = np.searchsorted(g, est.stamps)
    cand = []
    for i, (t, k) in enumerate(zip(est.stamps, pos)):
        for j in (k - 1, k):
            if 0 <= j < g.size and abs(g[j] - t) <= max_diff:
                cand.append((abs(g[j] - t), i, int(order[j])))
    cand.sort()
    used_e, used_g, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_e and j not in used_g:
            used_e.add(i)
            used_g.add(j)
            pairs.append((i, j))
    if not pairs:
        raise ValueError(
            f'no overlapping time stamps within {max_diff} s: estimate spans '
            f'[{est.stamps.min():.3f}, {est.stamps.max():.3f}] s, ground truth '
            f'[{gt.stamps.min():.3f}, {gt.stamps.max():.3f}] s')
    pairs.sort()
    a = np.array(pairs, dtype=int)
    return a[:, 0], a[:, 1]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False
            ) -> Tuple[np.ndarray, float]:
    """
    Least-squares ``dst ~ s R src + t`` (Umeyama 1991, Eqs. (34)-(42)).

    Returns the 4x4 ``T_dst_src`` (rotation and translation; scale applied to the rotation
    block only when ``with_scale``) and the scale.
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    n = src.shape[0]
    if n < 3:
        T = np.eye(4)
        if n:
            T[:3, 3] = dst.mean(axis=0) - src.mean(axis=0)
        return T, 1.0
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    sigma = xd.T @ xs / n                                 # Eq. (38)
    U, D, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:          # Eq. (39)
        S[2, 2] = -1.0
    R = U @ S @ Vt                                        # Eq. (40)
    var_s = (xs ** 2).sum() / n                           # Eq. (36)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0  # (42)
    t = mu_d - s * R @ mu_s                               # Eq. (41)
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T, s


def path_distances(poses: np.ndarray) -> np.ndarray:
    p = np.asarray(poses)[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------

def _rmse(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float('nan')


def _stats(a: np.ndarray) -> Dict[str, float]:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {'rmse': float('nan'), 'mean': float('nan'), 'median': float('nan'),
                'max': float('nan'), 'count': 0}
    return {'rmse': _rmse(a), 'mean': float(a.mean()), 'median': float(np.median(a)),
            'max': float(a.max()), 'count': int(a.size)}


def ate(P: np.ndarray, Q: np.ndarray, align: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """
    Per-pose position errors (m) of estimate ``P`` vs ground truth ``Q`` and the alignment.

    With ``align`` the estimate is first moved by the Umeyama rigid transform ``T_gt_est``.
    """
    T = umeyama(P[:, :3, 3], Q[:, :3, 3])[0] if align else np.eye(4)
    moved = P[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return np.linalg.norm(moved - Q[:, :3, 3], axis=1), T


def relative_errors(P: np.ndarray, Q: np.ndarray, pairs: np.ndarray
                    ) -> Tuple[np.ndarray, np.ndarray]:
    """Compute translation (m) and rotation (rad) of ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``."""
    if len(pairs) == 0:
        return np.zeros(0), np.zeros(0)
    i, j = pairs[:, 0], pairs[:, 1]
    dP = np.einsum('nij,njk->nik', invert(P[i]), P[j])
    dQ = np.einsum('nij,njk->nik', invert(Q[i]), Q[j])
    return motion_errors(dP, dQ)


def motion_errors(dP: np.ndarray, dQ: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Return translation (m) and rotation angle (rad) of ``E = dQ^-1 dP`` per motion."""
    E = np.einsum('nij,njk->nik', invert(dQ), dP)
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    c = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return te, np.arccos(c)


def distance_pairs(dist: np.ndarray, delta: float, step: int = 1) -> np.ndarray:
    """Pairs (i, j): j is the first frame at least ``delta`` metres of path after i."""
    starts = np.arange(0, dist.size, step)
    j = np.searchsorted(dist, dist[starts] + delta, side='left')
    ok = j < dist.size
    return np.column_stack([starts[ok], j[ok]])


def kitti_drift(P: np.ndarray, Q: np.ndarray, lengths: Optional[Sequence[float]] = None,
                step: int = 10) -> Dict[str, Any]:
    """
    KITTI odometry drift (Geiger et al. 2012 devkit, ``calcSequenceErrors``).

    Returns ``{'translation_pct', 'rotation_deg_per_100m', 'segments', 'lengths',
    'standard', 'note', 'per_length'}``.
    """
    dist = path_distances(Q)
    total = float(dist[-1])
    standard = lengths is None
    if lengths is None:
        lengths = [L for L in KITTI_LENGTHS if L < total]
        note = 'KITTI segments 100..800 m'
        if not lengths:
            standard = False
            lengths = [round(total * f, 3) for f in np.arange(0.1, 0.81, 0.1)] if total > 0 \
                else []
            note = (f'trajectory is {total:.1f} m long, shorter than the 100 m KITTI segments: '
                    f'used {len(lengths)} shorter segments of 10%..80% of its length '
                    f'({lengths[0] if lengths else 0:.2f}..{lengths[-1] if lengths else 0:.2f}'
                    ' m)')
        elif len(lengths) < len(KITTI_LENGTHS):
            note = (f'trajectory is {total:.1f} m long: KITTI segments '
                    f'{lengths[0]:.0f}..{lengths[-1]:.0f} m only')
    else:
        note = f'segments {", ".join(f"{L:g}" for L in lengths)} m'
    t_all, r_all, per = [], [], {}
    for L in lengths:
        if L <= 0:
            continue
        pairs = distance_pairs(dist, L, step)
        if len(pairs) == 0:
            continue
        te, re = relative_errors(P, Q, pairs)
        t_all.append(te / L)
        r_all.append(re / L)
        per[f'{L:g}'] = {'translation_pct': float(np.mean(te / L) * 100),
                         'rotation_deg_per_100m': float(np.degrees(np.mean(re / L)) * 100),
                         'segments': int(len(pairs))}
    if t_all:
        t = np.concatenate(t_all)
        r = np.concatenate(r_all)
        tp, rd, ns = float(t.mean() * 100), float(np.degrees(r.mean()) * 100), int(t.size)
    else:
        tp, rd, ns = float('nan'), float('nan'), 0
        note = f'trajectory is {total:.2f} m long: no segment to evaluate drift on'
    return {'translation_pct': tp, 'rotation_deg_per_100m': rd, 'segments': ns,
            'lengths': [float(L) for L in lengths], 'standard': bool(standard and ns > 0),
            'note': note, 'per_length': per}


@dataclass
class Evaluation:
    """All metrics of one estimate against ground truth (see :func:`evaluate`)."""

    num_matched: int
    num_estimate: int
    num_ground_truth: int
    length_m: float
    ate_aligned: Dict[str, float]
    ate_unaligned: Dict[str, float]
    rpe_frame_translation: Dict[str, float]
    rpe_frame_rotation_deg: Dict[str, float]
    rpe_metre_translation_pct: Dict[str, float]
    rpe_metre_rotation_deg_per_m: Dict[str, float]
    rpe_delta_m: float
    drift: Dict[str, Any]
    T_gt_est: np.ndarray
    stamps: np.ndarray = field(repr=False)
    errors_aligned: np.ndarray = field(repr=False)
    errors_unaligned: np.ndarray = field(repr=False)
    est_aligned: np.ndarray = field(repr=False)
    gt: np.ndarray = field(repr=False)

    def to_dict(self) -> Dict[str, Any]:
        return {'num_matched': self.num_matched, 'num_estimate': self.num_estimate,
                'num_ground_truth': self.num_ground_truth, 'length_m': self.length_m,
                'ate_aligned_m': self.ate_aligned, 'ate_unaligned_m': self.ate_unaligned,
                'rpe_per_frame': {'translation_m': self.rpe_frame_translation,
                                  'rotation_deg': self.rpe_frame_rotation_deg},
                'rpe_per_metre': {'delta_m': self.rpe_delta_m,
                                  'translation_pct': self.rpe_metre_translation_pct,
                                  'rotation_deg_per_m': self.rpe_metre_rotation_deg_per_m},
                'drift': self.drift, 'T_gt_est': self.T_gt_est.tolist()}


def evaluate(est: Trajectory, gt: Trajectory, max_diff: float = 0.02,
             rpe_delta_m: float = 1.0) -> Evaluation:
    """Associate ``est`` with ``gt`` and compute ATE, RPE and KITTI drift."""
    ie, ig = associate(est, gt, max_diff)
    if ie.size < 2:
        raise ValueError(f'only {ie.size} pose(s) of the estimate match the ground truth; '
                         'need at least 2')
    P, Q = est.poses[ie], gt.poses[ig]
    e_al, T = ate(P, Q, align=True)
    e_un, _ = ate(P, Q, align=False)
    frame_pairs = np.column_stack([np.arange(len(P) - 1), np.arange(1, len(P))])
    ft, fr = relative_errors(P, Q, frame_pairs)
    dist = path_distances(Q)
    mp = distance_pairs(dist, rpe_delta_m)
    mt, mr = relative_errors(P, Q, mp)
    seg = dist[mp[:, 1]] - dist[mp[:, 0]] if len(mp) else np.zeros(0)
    stamps = est.stamps[ie] if est.stamps is not None else ie.astype(float)
    moved = np.einsum('ij,njk->nik', T, P)
    return Evaluation(
        num_matched=int(ie.size), num_estimate=len(est), num_ground_truth=len(gt),
        length_m=float(dist[-1]), ate_aligned=_stats(e_al), ate_unaligned=_stats(e_un),
        rpe_frame_translation=_stats(ft), rpe_frame_rotation_deg=_stats(np.degrees(fr)),
        rpe_metre_translation_pct=_stats(100 * mt / seg if seg.size else seg),
        rpe_metre_rotation_deg_per_m=_stats(np.degrees(mr) / seg if seg.size else seg),
        rpe_delta_m=float(rpe_delta_m), drift=kitti_drift(P, Q), T_gt_est=T,
        stamps=stamps, errors_aligned=e_al, errors_unaligned=e_un, est_aligned=moved, gt=Q)


def deviation(P: np.ndarray, Q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Per-pose translation (m) and rotation (rad) difference of two pose lists."""
    E = np.einsum('nij,njk->nik', invert(np.asarray(Q)), np.asarray(P))
    return np.linalg.norm(E[:, :3, 3], axis=1), np.array([rotation_angle(e[:3, :3])
                                                          for e in E])
