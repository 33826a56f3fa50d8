"""
``rangereg sweep`` on Dask: wall time on 1 and 2 workers, and the engine's per-pair overhead.

One simulated sequence (default: 100 VLP-16 scans of the indoor scene) is written to a bag.
The pairs all do the same work: the same input and configuration, told apart by a node-only
parameter that the offline run does not read (``diagnostics.period``). Clusters are started
before the clock starts (their workers are warm).

1. Overhead, on a 1-worker embedded cluster, ``--repeats`` times in turn (after one untimed
   round): the pair run directly in this process (:func:`odometry_run`, the call of
   ``rangereg odometry``, numpy's BLAS on one thread as on a Dask worker), then a sweep of
   that one pair (:func:`run_sweep`: submit, run on the worker, row and trajectory file
   written). Alternating keeps both under the same load from other work. The overhead is the
   sweep's time against the direct run's, per round; the engine's own part is the sweep's
   wall time minus the pair's time on the worker (scheduling, transfers, files).
2. Scaling: a sweep of ``--pairs`` pairs on 1 worker, then on 2 workers.

Prints the figures; ``--json FILE`` writes them.

    python bench/sweep.py [--frames 100] [--pairs 6] [--repeats 5] [--scene indoor]
        [--sensor vlp16] [--config lidar_odometry]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import statistics
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rangereg_ros.cli.simulate import write_sequence  # noqa: E402
from rangereg_ros.odometry.offline import odometry_run  # noqa: E402
from rangereg_ros.odometry.sweep import dask_client, Pair, run_sweep  # noqa: E402
from rangereg_ros.sim.simulate import make_sequence  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402


def pairs_of(bag: Path, preset: str, n: int, first: int = 0):
    return [Pair(str(bag), preset, {'diagnostics.period': 1.0 + 0.01 * k})
            for k in range(first, first + n)]


def direct(bag: Path, preset: str) -> float:
    t0 = time.perf_counter()
    with threadpool_limits(limits=1, user_api='blas'):   # as on a Dask worker
        odo = odometry_run(bag, preset, {}, on_skip=lambda m: None)
    assert not odo.error, odo.error
    return time.perf_counter() - t0


def timed_sweep(client, pairs, out: Path):
    t0 = time.perf_counter()
    res = run_sweep(pairs, out, client, force=True)
    wall = time.perf_counter() - t0
    assert not res.failed, res.failed
    return wall, [float(r['wall_s']) for r in res.rows], res.rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--frames', type=int, default=100)
    ap.add_argument('--pairs', type=int, default=6)
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--scene', default='indoor')
    ap.add_argument('--sensor', default='vlp16')
    ap.add_argument('--config', default='lidar_odometry')
    ap.add_argument('--json', metavar='FILE')
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bag = tmp / 'seq'
        write_sequence(bag, make_sequence(args.scene, args.sensor, frames=args.frames, seed=1))
        rounds = []
        with dask_client(workers=1) as client:
            for k in range(args.repeats + 1):      # round 0 warms both sides, untimed
                d = direct(bag, args.config)
                s, on, _ = timed_sweep(client, pairs_of(bag, args.config, 1, k), tmp / 'one')
                if k:
                    rounds.append((d, s, on[0]))
            w1, on1, rows1 = timed_sweep(client, pairs_of(bag, args.config, args.pairs),
                                         tmp / 'w1')
        with dask_client(workers=2) as client:
            w2, on2, rows2 = timed_sweep(client, pairs_of(bag, args.config, args.pairs),
                                         tmp / 'w2')
        same = len({(tmp / w / r['trajectory']).read_bytes()
                    for w, rows in (('w1', rows1), ('w2', rows2)) for r in rows}) == 1
    over = [100.0 * (s - d) / d for d, s, _ in rounds]
    engine = [s - on for _, s, on in rounds]
    fig = {
        'frames': args.frames, 'scene': args.scene, 'sensor': args.sensor,
        'config': args.config, 'cores': os.cpu_count(),
        'load_average': [load0, os.getloadavg()[0]],
        'rounds_direct_sweep_onworker_s': rounds,
        'overhead_pct_median': statistics.median(over), 'overhead_pct': over,
        'engine_s_median': statistics.median(engine),
        'engine_pct_median': statistics.median(
            100.0 * (s - on) / on for _, s, on in rounds),
        'pairs': args.pairs, 'sweep_1_worker_s': w1, 'sweep_2_workers_s': w2,
        'speed_up': w1 / w2, 'pair_on_1_worker_s': on1, 'pair_on_2_workers_s': on2,
        'workers_used': [len({r['worker'] for r in rows1}), len({r['worker'] for r in rows2})],
        'identical_trajectories': same,
    }
    print(f'{args.frames} {args.sensor} scans of {args.scene}, {args.config}; '
          f'{os.cpu_count()} cores, load average {load0:.1f} -> {os.getloadavg()[0]:.1f}')
    print('  overhead, direct run vs a 1-pair sweep on 1 warm worker, in turn:')
    for (d, s, on), o in zip(rounds, over):
        print(f'    direct {d:.3f} s, sweep {s:.3f} s ({o:+.1f} %; the pair on the worker '
              f'{on:.3f} s)')
    print(f'    median {fig["overhead_pct_median"]:+.1f} %; the engine alone (sweep minus the '
          f'pair on the worker) {1000 * fig["engine_s_median"]:.0f} ms = '
          f'{fig["engine_pct_median"]:.1f} %')
    print(f'  {args.pairs} pairs: 1 worker {w1:.2f} s (a pair {statistics.mean(on1):.2f} s on '
          f'the worker), 2 workers {w2:.2f} s (a pair {statistics.mean(on2):.2f} s; '
          f'{fig["workers_used"][1]} workers used): speed-up {w1 / w2:.2f}x')
    print(f'  every pair\'s trajectory identical: {same}')
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
