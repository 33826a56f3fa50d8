"""
A deforming closed surface with known tracks: a tongue-like blob over a sequence of frames.

Laskov & Kambhamettu (PAMI 2003, sec. 6) track the tongue surface through 12 frames of one
utterance and compare the correspondences between consecutive surfaces with tags that move
with the tissue. This module simulates that experiment with a known motion: the material
is an ellipsoid (semi-axes ``a`` > ``b`` > ``c`` along x, y, z [m]), and frame ``k`` of
``F`` (phase ``t = k / (F - 1)``) maps a material point ``p`` by

1. a stretch along the tongue ``x -> s(t) x`` with ``s(t) = 1 + stretch sin(pi t)`` and
   the thickness thinned as ``z -> z / sqrt(s)`` (roughly volume-preserving);
2. a bend of the stretched body about the y axis with curvature ``kappa(t) = kappa_max t``
   (the midline ``z = 0`` is rolled isometrically onto a circle of radius 1/kappa, the
   same isometric roll as the bench's paper bending);
3. a translation of the root, ``lift t`` along z.

Every frame is sampled independently (new random material points, as independent scans),
so consecutive surfaces share no points; the tags (``tags`` material points) give the
ground-truth tracks. The modulus of dilation of the motion between two frames is known in
closed form on the midline only; the tests use the tracks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import sys
from typing import List, Optional

import numpy as np

from rangereg_ros.core.types import FloatArray


@dataclass
class DeformingSequence:
    """
    Independently sampled frames of a deforming closed surface and tag tracks.

    ``frames[k]`` is the (N_k, 3) surface of frame k [m]; ``tracks[k]`` the (T, 3) positions
    of the tags at frame k (``tracks[0]`` lies on ``frames[0]``'s surface, not on its
    samples); ``material`` the (T, 3) tag positions on the undeformed ellipsoid; ``phase``
    the phase ``t`` of each frame.
    """

    frames: List[FloatArray]
    tracks: FloatArray
    material: FloatArray
    phase: FloatArray


def ellipsoid_points(rng: np.random.Generator, n: int, axes=(0.04, 0.025, 0.015)
                     ) -> FloatArray:
    """Sample ``n`` points on an ellipsoid surface, about uniformly per area (rejection)."""
    a = np.asarray(axes, dtype=float)
    out = []
    count = 0
    while count < n:
        u = rng.normal(size=(2 * n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        p = u * a
        # area element of the map sphere -> ellipsoid is proportional to |grad| of the
        # implicit function times the product of the axes: accept with that weight
        g = np.linalg.norm(p / a ** 2, axis=1) * np.prod(a)
        keep = rng.uniform(0, g.max(), g.shape[0]) < g
        out.append(p[keep])
        count += int(keep.sum())
    return np.vstack(out)[:n]


def deform(material: FloatArray, t: float, stretch: float = 0.25,
           kappa_max: float = 25.0, lift: float = 0.01) -> FloatArray:
    """Map material points of the blob to their position at phase ``t`` in [0, 1]."""
    p = np.asarray(material, dtype=float)
    s = 1.0 + stretch * np.sin(np.pi * t)
    x, y, z = p[:, 0] * s, p[:, 1], p[:, 2] / np.sqrt(s)
    k = kappa_max * t
    if k > 1e-9:
        r = 1.0 / k
        th = x / r
        # roll the midline onto the circle, keeping each point's distance z from it
        x, z = (r - z) * np.sin(th), r - (r - z) * np.cos(th)
    return np.c_[x, y, z + lift * t]


def deforming_sequence(frames: int = 12, points: int = 1500, tags: int = 20, seed: int = 0,
                       noise: float = 0.0, stretch: float = 0.25, kappa_max: float = 25.0,
                       axes=(0.04, 0.025, 0.015)) -> DeformingSequence:
    """
    Build the tongue-like sequence: ``frames`` surfaces of ``points`` samples and tag tracks.

    ``noise`` is the standard deviation [m] of Gaussian noise added to every sample (not to
    the tracks).
    """
    if frames < 2:
        raise ValueError(f'a sequence needs at least 2 frames, got {frames}')
    if points < 50 or tags < 1:
        raise ValueError(f'need at least 50 points and 1 tag, got {points} and {tags}')
    rng = np.random.default_rng(seed)
    phase = np.linspace(0.0, 1.0, frames)
    material = ellipsoid_points(rng, tags, axes)
    out, tracks = [], []
    for t in phase:
        m = ellipsoid_points(rng, points, axes)
        f = deform(m, t, stretch, kappa_max)
        if noise > 0:
            f = f + rng.normal(scale=noise, size=f.shape)
        out.append(f)
        tracks.append(deform(material, t, stretch, kappa_max))
    return DeformingSequence(frames=out, tracks=np.stack(tracks), material=material,
                             phase=phase)


def write_sequence(seq: DeformingSequence, folder, fmt: str = 'txt') -> List[Path]:
    """Write ``frame_00.<fmt>`` ... and ``tracks.txt`` (rows: frame tag x y z) to ``folder``."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, f in enumerate(seq.frames):
        p = d / f'frame_{k:02d}.{fmt}'
        if fmt == 'ply':
            from rangereg_ros.core.io import write_ply
            write_ply(p, f, dtype='float64')
        else:
            np.savetxt(p, f, fmt='%.9g')
        paths.append(p)
    F, T, _ = seq.tracks.shape
    rows = np.c_[np.repeat(np.arange(F), T), np.tile(np.arange(T), F),
                 seq.tracks.reshape(-1, 3)]
    np.savetxt(d / 'tracks.txt', rows, fmt=['%d', '%d', '%.9g', '%.9g', '%.9g'],
               header='frame tag x y z [m]: tags moving with the simulated tissue')
    return paths


def main(argv: Optional[List[str]] = None) -> int:
    """Write the default sequence to a folder: ``python -m rangereg_ros.sim.deforming DIR``."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print('usage: python -m rangereg_ros.sim.deforming OUTDIR', file=sys.stderr)
        return 2
    write_sequence(deforming_sequence(), args[0])
    return 0


if __name__ == '__main__':
    sys.exit(main())
