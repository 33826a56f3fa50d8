"""2-D laser odometry on the real CARMEN logs of the shared data and on the 2-D simulator.

Real logs (radish_2d_laser: intel, fr079, mit-csail; wheel odometry only, no ground truth):
``rangereg odometry``'s code path with its defaults for 2-D laser input (the planar_2d preset),
with the log's wheel odometry as the prior (the default) and without it (constant velocity
only). Printed per run: scans aligned, milliseconds per scan, and the agreement of the laser
increments with the wheel increments over 1 s windows (median and 95th percentile, translation
and rotation). The wheels drift (the Intel log's raw odometry turns about 0.15 degrees per
scan too far), so agreement is a sanity check against gross matcher failures, not an error:
look at the written top views (``--plots DIR``) to judge the maps.

The error, where a log has them: the Freiburg SLAM benchmark's hand-verified relations
(Kuemmerle et al. 2009; ``test/data/slam_benchmark``: intel, fr079), mean +- standard deviation
of the local relations (span <= 10 s) for the laser odometry and for the wheel odometry over the
same relations. ``--held-out LOG`` adds a log nobody here tuned on: a GMapping-corrected log
(``*.gfs.log``) is scored against the relations of its consecutive corrected poses (a SLAM
estimate, so a reference good to a few centimetres, not ground truth); ``--held-out-relations
FILE`` gives its relations instead.

planar_2d searches every scan with the correlative scan matcher (``correlative.mode:
always``, core/correlative.py); ``--baseline`` adds the rows without it
(``correlative.mode=off``), and ``--set KEY=VALUE`` overrides any pipeline or registration
parameter for all rows. Both wall-clock and CPU milliseconds per scan are printed: on a shared
machine the CPU time is the one to compare.

The agreement figures used to be fragile: before the 10 m local map (session 8) a nanometre of
noise on every point (``--perturb K``) moved the Intel log's p95 agreement between 0.057 and
0.117 m and MIT's between 0.240 and 0.424 m (6 runs each), because the first 1e-13 m
difference between two runs grew, at some scan, into another decision (another correlative
peak, an inlier more or less). Since then the draws move less (README: Intel 0.043-0.044 m
with the wheels, 0.068-0.098 m laser alone, over four); ``--perturb`` still shows it. The
relation errors are the figures to compare.

Simulator (indoor scene, 2-D laser, 0.25 degree beams over 270 degrees, ground truth): final
and maximum position error and maximum heading error of the same pipeline.

    python bench/laser_2d.py [--limit 3000] [--plots bench/laser_2d] [--baseline] [--perturb K]
        [--held-out mexico.gfs.log [--held-out-relations FILE]]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import DATA, with_point_noise  # noqa: E402
from rangereg_ros.cli import CliError, parse_sets  # noqa: E402
from rangereg_ros.carmen import pose2d_to_matrix, read_carmen  # noqa: E402
from rangereg_ros.cli.odometry import plot_map  # noqa: E402
from rangereg_ros.core.geometry import invert  # noqa: E402
from rangereg_ros.eval.relations import (read_relations, relation_errors,  # noqa: E402
                                         relations_of)
from rangereg_ros.eval.trajectory import relative_errors  # noqa: E402
from rangereg_ros.odometry.config import LASER_PRESET  # noqa: E402
from rangereg_ros.odometry.node_config import node_configs  # noqa: E402
from rangereg_ros.odometry.offline import MapCollector, open_input, run_pipeline  # noqa: E402
from rangereg_ros.odometry.pipeline import ScanPipeline  # noqa: E402
from rangereg_ros.sim.simulate import make_sequence  # noqa: E402

LOGS = ('intel', 'fr079', 'mit-csail')
RELATIONS = Path(__file__).resolve().parents[1] / 'test' / 'data' / 'slam_benchmark'


def log_path(name: str) -> Path:
    """A shared log by name, or a path."""
    return DATA / 'radish_2d_laser' / f'{name}.clf.bz2' if name in LOGS else Path(name)


def reference_of(name: str, relations: Path = None):
    """
    (relations, wheel trajectory or None, original scan stamps) of a log.

    Relations: the benchmark's file, ``relations``, or a corrected log's consecutive poses;
    None when the log has none of them.
    """
    log = read_carmen(log_path(name))
    scans = log.scans()
    stamps = np.array([r.stamp_s for r in scans])
    poses = pose2d_to_matrix([r.laser_pose for r in scans])
    if relations is None and name in LOGS and (RELATIONS / f'{name}.relations.xz').is_file():
        relations = RELATIONS / f'{name}.relations.xz'
    if relations is not None:
        rel = read_relations(relations)
    elif log.corrected:
        n = len(scans)
        rel = relations_of(stamps, poses, np.column_stack([np.arange(n - 1), np.arange(1, n)]))
    else:
        rel = None
    return rel, (None if log.corrected else poses), stamps


def relation_columns(rel, wheel, stamps, run) -> str:
    """Laser and wheel relation errors over the same (local) relations."""
    if rel is None:
        return ''
    idx = np.array(run.indices, dtype=int)
    laser = relation_errors(stamps[idx], np.array(run.poses), rel)
    text = f'   relations: laser {laser.line()}'
    if wheel is not None:
        n = run.total_input
        text += f', wheels {relation_errors(stamps[:n], wheel[:n], rel).line()}'
    return text


def wheel_agreement(poses: np.ndarray, wheel: np.ndarray, stamps: np.ndarray,
                    window: float = 1.0):
    """Translation [m] and rotation [deg] of (wheel increment)^-1 (laser increment), 1 s apart."""
    j = np.searchsorted(stamps, stamps + window)
    ok = j < stamps.shape[0]
    i, j = np.flatnonzero(ok), j[ok]
    te, re = relative_errors(poses, wheel, np.column_stack([i, j]))
    return te, np.degrees(re)


def real_log(name: str, limit: int, use_wheels: bool, plots: Path = None,
             overrides: dict = None, label: str = '', perturb: int = -1,
             reference=None) -> str:
    path = log_path(name)
    configs = node_configs(LASER_PRESET, overrides or None)
    total, scans = open_input(path, on_skip=lambda m: None)
    if perturb >= 0:
        scans = with_point_noise(scans, perturb, 1e-9)      # a nanometre
        label = f'{label}, ' if label else ''
        label += f'nm noise {perturb}'
    collect = MapCollector()
    t0, c0 = time.perf_counter(), time.process_time()
    run = run_pipeline(scans, configs, limit=limit, use_odometry=use_wheels,
                       on_skip=lambda m: None, on_scan=collect)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    poses, stamps = np.array(run.poses), np.array(run.stamps)
    wheel = np.array(collect.wheel)
    if wheel.shape[0] == poses.shape[0]:
        et, er = wheel_agreement(poses, wheel, stamps)
    else:                           # a log without wheel odometry
        et = er = np.full(1, np.nan)
    tag = ('wheel prior' if use_wheels else 'no wheels') + (f', {label}' if label else '')
    if plots is not None and wheel.shape[0] == poses.shape[0]:
        plots.mkdir(parents=True, exist_ok=True)
        wheel_odom = np.einsum('ij,njk->nik', poses[0] @ invert(wheel[0]), wheel)
        suffix = ('wheel' if use_wheels else 'cv') + (f'_{label}'.replace(' ', '_')
                                                      if label else '')
        plot_map(str(plots / f'{name}_{suffix}.png'), collect.cloud(),
                 [('laser odometry', poses), ('wheel odometry', wheel_odom)],
                 f'{name}: {len(poses)} scans, planar_2d, {tag}')
    n = max(1, run.total_input)
    rel = relation_columns(*reference, run) if reference is not None else ''
    return (f'{path.name.split(".")[0]:10s} {tag:24s} {len(poses):5d}/{run.total_input:<5d} '
            f'{1000 * wall / n:6.1f} {1000 * cpu / n:6.1f}   '
            f'{np.median(et):.3f} / {np.percentile(et, 95):.3f}   '
            f'{np.median(er):.2f} / {np.percentile(er, 95):.2f}{rel}')


def simulated(frames: int = 300, overrides: dict = None) -> str:
    seq = make_sequence('indoor', 'laser2d', frames=frames, seed=0)
    _, gt = seq.ground_truth()
    configs = node_configs(LASER_PRESET, overrides or None)
    pipe = ScanPipeline(configs.registration, configs.pipeline)
    t0 = time.perf_counter()
    est = np.array([pipe.process(s.points[:, :2], s.stamp).T_odom_sensor
                    for s in seq.scans()])
    ms = 1000 * (time.perf_counter() - t0) / frames
    err = np.linalg.norm(est[:, :2, 3] - gt[:, :2, 3], axis=1)
    dyaw = np.arctan2(est[:, 1, 0], est[:, 0, 0]) - np.arctan2(gt[:, 1, 0], gt[:, 0, 0])
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * dyaw))))
    length = float(np.sum(np.linalg.norm(np.diff(gt[:, :2, 3], axis=0), axis=1)))
    return (f'simulated indoor 2-D laser, {frames} scans over {length:.1f} m: final position '
            f'error {err[-1]:.3f} m, max {err.max():.3f} m, max heading error {dyaw.max():.2f} '
            f'deg, {ms:.1f} ms/scan')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--limit', type=int, default=3000, help='scans per log (0: all)')
    ap.add_argument('--logs', default=','.join(LOGS))
    ap.add_argument('--plots', type=Path, default=None, help='folder for top-view PNGs')
    ap.add_argument('--baseline', action='store_true',
                    help='also the rows without the correlative search (correlative.mode=off)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='parameter override for every row (repeatable)')
    ap.add_argument('--no-sim', action='store_true', help='skip the simulator row')
    ap.add_argument('--held-out', action='append', default=[], metavar='LOG',
                    help='a further CARMEN log, scored against --held-out-relations or, for a '
                    'corrected *.gfs.log, its consecutive corrected poses (repeatable)')
    ap.add_argument('--held-out-relations', default=None, type=Path, metavar='FILE',
                    help='relations file of the (first) --held-out log')
    ap.add_argument('--perturb', type=int, default=0, metavar='K',
                    help='also K runs of each row with every point moved by about a nanometre '
                    '(seeds 1..K): how far the agreement figures move under float-level noise')
    args = ap.parse_args()
    try:
        overrides = parse_sets(args.set)
    except CliError as err:
        raise SystemExit(str(err))
    variants = [('', overrides)]
    if args.baseline:
        variants.append(('no search', {**overrides, 'correlative.mode': 'off'}))
    warnings.simplefilter('ignore')
    print('log        prior                    aligned     ms/scan (wall cpu)  vs wheels over '
          '1 s: trans median / p95 [m]  rot median / p95 [deg]')
    names = [n for n in args.logs.split(',') if n] + args.held_out
    for name in names:
        rel_file = args.held_out_relations if args.held_out and name == args.held_out[0] \
            else None
        reference = reference_of(name, rel_file)
        priors = (True, False) if reference[1] is not None or name in LOGS else (False,)
        for label, ov in variants:
            for use_wheels in priors:
                print(real_log(name, args.limit, use_wheels, args.plots, ov, label,
                               reference=reference), flush=True)
                for k in range(1, args.perturb + 1):
                    print(real_log(name, args.limit, use_wheels, None, ov, label, perturb=k,
                                   reference=reference), flush=True)
    if args.no_sim:
        return 0
    print(simulated(overrides=overrides))
    return 0


if __name__ == '__main__':
    sys.exit(main())
