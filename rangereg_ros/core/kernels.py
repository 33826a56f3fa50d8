"""
Compile every numba kernel of the package once, into numba's on-disk cache.

``make`` runs ``python -m rangereg_ros.core.kernels`` after building, so that the first scan
of a node or a command loads the compiled kernels from the cache (well under a second)
instead of compiling them (about 10 s on a 2-core machine). A changed kernel source is
recompiled on its first use and cached again.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from . import geometry, metrics, voxel, voxel_hash


def warm_up() -> float:
    """Compile or load every kernel; returns the seconds it took."""
    t0 = time.perf_counter()
    voxel_hash.warm_up()
    eye = np.tile(np.eye(3), (2, 1, 1))
    metrics._gicp_system(np.zeros((2, 3)), np.ones((2, 3)), eye, eye, np.ones(2))
    metrics._plane_system(np.zeros((2, 3)), np.ones((2, 3)), np.ones((2, 3)), np.ones(2))
    geometry.symmetric_eig3(eye)
    geometry.rotate_covariances(np.eye(3), eye, np.zeros(1, dtype=np.int64))
    pts = np.array([[0.1, 0.2, 0.3], [0.2, 0.2, 0.2], [1.5, 0.0, 0.0]])
    voxel.voxel_keys(pts, 1.0)
    voxel.voxel_downsample(pts, 1.0)
    for dtype in (np.float32, np.float64):
        geometry.range_filter(pts.astype(dtype), None, 0.0, 10.0)
        geometry.range_filter(pts.astype(dtype), np.zeros(3), 0.0, 10.0)
    return time.perf_counter() - t0


def main() -> int:
    print(f'rangereg_ros: numba kernels ready in {warm_up():.1f} s', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
