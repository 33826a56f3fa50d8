"""
Synthetic expressions on a real face scan: a smile and an opening mouth, with known motion.

The face is CPD's face-x scan (``cpd_nonrigid_probreg`` in the shared data, millimetres, the
face looking along -z). The mouth centre is where the real face-x -> face-y motion is largest.
Both deformations are smooth and known at every point, so a fitted motion field can be scored
by its correspondence error (``bench/nonrigid.py``, ``test/test_nonrigid_large.py``).
"""

from __future__ import annotations

import numpy as np

from rangereg_ros.core.types import FloatArray

#: mouth centre (x, y) [mm] of the face-x scan
MOUTH = np.array([115.0, -47.0])


def mouth_depth(face: FloatArray, mouth: FloatArray = MOUTH) -> float:
    """Return the median z [mm] of the face within 15 mm (in x, y) of the mouth centre."""
    d = np.sum((face[:, :2] - mouth) ** 2, axis=1)
    return float(np.median(face[d < 15.0 ** 2, 2]))


def smile(points: FloatArray, size: float, zm: float, mouth: FloatArray = MOUTH) -> FloatArray:
    """
    Move the mouth corners (25 mm either side) up, out and back by up to ``size`` [mm].

    Each corner's motion has a fixed direction and falls off as a Gaussian of 15 mm about the
    corner (at the mouth's depth ``zm``).
    """
    out = points.copy()
    for side in (-1.0, 1.0):
        c = np.array([mouth[0], mouth[1] + side * 25.0, zm])
        w = np.exp(-np.sum((points - c) ** 2, axis=1) / (2 * 15.0 ** 2))
        d = np.array([-0.7, 0.5 * side, 0.3])
        out += size * w[:, None] * d / np.linalg.norm(d)
    return out


def open_mouth(points: FloatArray, deg: float, zm: float,
               mouth: FloatArray = MOUTH) -> FloatArray:
    """
    Rotate the jaw below the mouth by ``deg`` about a hinge 30 mm up and 80 mm behind it.

    The rotation blends in over 10 mm below the mouth (smoothstep); a positive angle moves the
    chin down (+x) and back (+z).
    """
    t = np.clip((points[:, 0] - (mouth[0] + 3.0)) / 10.0, 0.0, 1.0)
    w = t * t * (3 - 2 * t)
    pivot = np.array([mouth[0] - 30.0, zm + 80.0])
    ang = np.radians(deg) * w
    xz = points[:, [0, 2]] - pivot
    c, s = np.cos(ang), np.sin(ang)
    out = points.copy()
    out[:, 0] = c * xz[:, 0] - s * xz[:, 1] + pivot[0]
    out[:, 2] = s * xz[:, 0] + c * xz[:, 1] + pivot[1]
    return out
