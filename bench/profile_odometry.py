"""
CPU profile of the odometry on one simulated sequence: where the time per scan goes.

Runs the node's pipeline (``run_pipeline``, as ``bench/odometry.py`` does, kiss-icp off) over
a simulated VLP-16 sequence under cProfile with ``time.process_time`` as the clock, so that
time spent in other threads (numba's, the k-d tree's workers) is counted, after 5 warm-up
scans. Prints CPU and wall ms per scan and the functions by own time and by cumulative time.
CPU exceeds wall: the parallel kernels run on both cores, and OpenMP's threads spin-wait a
while after each parallel region (counted as CPU, attributed to the kernel that ran before).

    python bench/profile_odometry.py [--scene street|indoor] [--sweep] [--frames 130]
        [--preset lidar_odometry] [--top 25]
"""

from __future__ import annotations

import argparse
import cProfile
from pathlib import Path
import pstats
import sys
import time

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from odometry import overrides, simulated  # noqa: E402
from rangereg_ros.odometry.node_config import node_configs  # noqa: E402
from rangereg_ros.odometry.offline import run_pipeline  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--scene', default='street', choices=('street', 'indoor'))
    ap.add_argument('--sweep', action='store_true', help='scans swept while moving (deskew)')
    ap.add_argument('--sensor', default='vlp16', choices=('vlp16', 'hdl64'))
    ap.add_argument('--frames', type=int, default=130)
    ap.add_argument('--preset', default='lidar_odometry')
    ap.add_argument('--top', type=int, default=25)
    args = ap.parse_args()
    scans, _ = simulated(args.scene, args.sweep, args.frames, args.sensor)
    configs = node_configs(args.preset, overrides(args.scene, args.sweep))
    run_pipeline(iter(scans[:5]), configs, on_skip=lambda m: None)     # kernels, caches
    prof = cProfile.Profile(time.process_time)
    t0 = time.process_time()
    prof.enable()
    run = run_pipeline(iter(scans), configs, on_skip=lambda m: None)
    prof.disable()
    cpu = time.process_time() - t0
    print(f'{args.scene}{" swept" if args.sweep else ""}, {args.preset}: {len(run.poses)} '
          f'scans, CPU {1e3 * cpu / len(scans):.1f} ms a scan, wall {run.ms_per_scan:.1f} ms')
    stats = pstats.Stats(prof)
    stats.sort_stats('tottime').print_stats(args.top)
    stats.sort_stats('cumtime').print_stats(args.top)
    return 0


if __name__ == '__main__':
    sys.exit(main())
