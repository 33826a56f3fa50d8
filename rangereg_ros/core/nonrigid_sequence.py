"""
Nonrigid motion through a sequence of surfaces: per-pair fields and composed tracks.

Laskov & Kambhamettu (PAMI 2003, sec. 6.3) estimate the motion of the tongue surface
between consecutive frames of an utterance and follow points through the whole sequence.
Here every consecutive pair ``(S_k, S_k+1)`` gets its own field ``v_k`` (a
:class:`~.nonrigid.NonrigidMotion` fit, the surfaces sampled independently), and a tracked
point moves by the composed fields

    p_{k+1} = p_k + v_k(p_k),

so a track is the image of its start under ``v_{F-2} o ... o v_0``. Along a track the
modulus of dilation composes multiplicatively (area ratios of consecutive maps: the first
fundamental forms chain, Kambhamettu & Goldgof 1994), ``delta_0k = prod_j delta_j(p_j)``,
and the per-frame divergence is that of the pair field at the track point. Per-frame errors
against ground-truth tracks (tags that move with the tissue) are the mean distances
``|p_k - g_k|``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .nonrigid import MotionConfig, MotionResult, NonrigidMotion
from .types import FloatArray


@dataclass
class SequenceResult:
    """
    Motion through a sequence of F surfaces (F - 1 pair fields), SI units.

    ``pairs[k]`` is the :class:`MotionResult` of frame k onto k + 1 (per-point dilation and
    divergence of every sample of frame k); ``tracks`` the (F, T, D) positions of the
    tracked points; ``track_dilation``/``track_divergence`` the (F - 1, T) modulus of
    dilation and divergence of each pair field at the track points, and
    ``track_dilation_total`` their running product (F, T) (area ratio to frame 0);
    ``errors`` the (F, T) distances to ground-truth tracks (None without them).
    """

    pairs: List[MotionResult]
    tracks: FloatArray
    track_dilation: FloatArray
    track_divergence: FloatArray
    track_dilation_total: FloatArray
    errors: Optional[FloatArray] = None
    time_s: float = 0.0
    starts: List[str] = field(default_factory=list)

    @property
    def frame_errors(self) -> Optional[FloatArray]:
        """Mean track error per frame [m] (frame 0 is the start: 0)."""
        return None if self.errors is None else self.errors.mean(axis=1)

    def summary(self) -> Dict[str, Any]:
        """Return a JSON-ready dict: frames, per-frame errors, dilation and divergence."""
        out: Dict[str, Any] = {
            'frames': int(self.tracks.shape[0]), 'tracks': int(self.tracks.shape[1]),
            'pairs': [p.summary() for p in self.pairs],
            'track_dilation_median': [float(v) for v in np.median(self.track_dilation, 1)],
            'track_divergence_median': [float(v) for v in np.median(self.track_divergence,
                                                                    1)],
            'track_dilation_total_median': [float(v) for v in
                                            np.median(self.track_dilation_total, 1)],
            'starts': list(self.starts), 'time_s': float(self.time_s)}
        if self.errors is not None:
            out['frame_errors'] = [float(v) for v in self.frame_errors]
            out['mean_error'] = float(self.errors[1:].mean())
            out['final_error'] = float(self.frame_errors[-1])
        return out


def analyze_sequence(surfaces: Sequence[Any], config: Any = None,
                     track_points: Any = None, ground_truth: Any = None,
                     num_tracks: int = 20,
                     callback: Optional[Callable[[Dict[str, Any]], None]] = None
                     ) -> SequenceResult:
    """
    Fit the field of every consecutive pair and compose it along tracks.

    Parameters
    ----------
    surfaces : sequence of (N_k, D) arrays
        The frames in order (surfaces D = 3 or curves D = 2), sampled independently.
    config : MotionConfig, dict or None
        Motion parameters of every pair.
    track_points : (T, D) array, optional
        Points of frame 0 to track; default: the ground truth's frame 0, else
        ``num_tracks`` farthest points of frame 0.
    ground_truth : (F, T, D) array, optional
        True track positions per frame: gives ``errors``.
    num_tracks : int
        Points tracked by default (without ``track_points`` and ground truth).
    callback : callable, optional
        Called after each pair with ``{'pair', 'pairs', 'elapsed_s'}``.

    """
    t0 = time.perf_counter()
    frames = [np.asarray(s, dtype=np.float64) for s in surfaces]
    if len(frames) < 2:
        raise ValueError(f'a sequence needs at least 2 surfaces, got {len(frames)}')
    dim = frames[0].shape[1] if frames[0].ndim == 2 else -1
    for k, f in enumerate(frames):
        if f.ndim != 2 or f.shape[1] != dim or dim not in (2, 3):
            raise ValueError(f'surface {k} has shape {f.shape}; every surface must be (N, 3) '
                             f'or every one (N, 2)' if k else
                             f'surface 0 has shape {f.shape}; expected (N, 3) or (N, 2)')
    gt = None
    if ground_truth is not None:
        gt = np.asarray(ground_truth, dtype=np.float64)
        if gt.ndim != 3 or gt.shape[0] != len(frames) or gt.shape[2] != dim:
            raise ValueError(f'ground-truth tracks must have shape (F={len(frames)}, T, '
                             f'{dim}), got {gt.shape}')
    if track_points is None:
        track_points = gt[0] if gt is not None else _spread(frames[0], num_tracks)
    p = np.asarray(track_points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != dim or p.shape[0] == 0:
        raise ValueError(f'track points must have shape (T, {dim}), got {p.shape}')
    if gt is not None and gt.shape[1] != p.shape[0]:
        raise ValueError(f'{p.shape[0]} track points but {gt.shape[1]} ground-truth tracks')
    cfg = config if isinstance(config, MotionConfig) else MotionConfig.from_dict(config or {})
    tracks = [p]
    dil, div, results, starts = [], [], [], []
    for k in range(len(frames) - 1):
        est = NonrigidMotion(cfg).fit(frames[k], frames[k + 1])
        r = est.result_
        results.append(r)
        starts.append(getattr(est, 'start_', 'zero'))
        # per-point quantities at the track points: those of the nearest sample of frame k
        _, nn = cKDTree(frames[k]).query(tracks[-1])
        dil.append(r.dilation[nn])
        div.append(r.divergence[nn])
        tracks.append(tracks[-1] + est.predict(tracks[-1]))
        if callback is not None:
            callback({'pair': k + 1, 'pairs': len(frames) - 1,
                      'elapsed_s': time.perf_counter() - t0})
    tr = np.stack(tracks)
    dil_a = np.array(dil)
    total = np.vstack([np.ones((1, p.shape[0])), np.cumprod(dil_a, axis=0)])
    errors = None if gt is None else np.linalg.norm(tr - gt, axis=2)
    return SequenceResult(pairs=results, tracks=tr, track_dilation=dil_a,
                          track_divergence=np.array(div), track_dilation_total=total,
                          errors=errors, time_s=time.perf_counter() - t0, starts=starts)


def _spread(points: FloatArray, m: int) -> FloatArray:
    """Farthest-point subset of ``m`` points (deterministic: starts at the centroid's nearest)."""
    m = min(m, points.shape[0])
    chosen = [int(np.argmin(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))]
    d = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for _ in range(1, m):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.sum((points - points[chosen[-1]]) ** 2, axis=1))
    return points[chosen]
