"""LiDAR odometry benchmark: our presets and kiss-icp over the same sequences, in one run.

Sequences: simulated street and indoor (VLP-16 and HDL-64E, rows ``street``, ``street_64``,
...; static scans and scans swept while moving, with deskewing on for both methods), the swept
street written in every per-point time convention of ``rangereg simulate --time-convention``
(the same points, re-stamped and encoded as each driver does, decoded by the node's decoder;
ours with ``deskew: auto``, kiss-icp given the same decoded times, which it normalises to the
sweep itself), and the real outdoor pair koide3_gicp_outdoor_pair of the shared data (two
scans; the reference T_target_source of small_gicp replaces drift), the real car pair
libpointmatcher_car_pair (its reference pose gT), and the real 2-D laser logs of the shared
data (``intel_2d``, ``fr079_2d``, ``mit-csail_2d``: the first ``--laser-scans`` scans, the 2-D
pipeline's defaults with the log's wheel odometry as the prior and without it; no ground truth,
so the row gives the agreement with the wheel odometry over 1 s windows, as bench/laser_2d.py
does, which also has the nanometre draws and the plots). Prints per sequence and method: KITTI
drift (% and deg/100 m; shorter segments when the run is under 100 m, as the evaluator says),
ATE (aligned RMSE), milliseconds per scan and our time relative to kiss-icp's, measured in this
process. On the convention rows each method is compared with the ground truth at its own pose
instant: ours the sweep's middle (``ScanResult.stamp_s``), kiss-icp's the scan's last point.

Usage: python bench/odometry.py [--frames 120] [--presets lidar_odometry,default]
       [--conventions all|none|ouster,velodyne,...] [--convention-draws K]
       [--sequences street,...,outdoor_pair,car_pair,intel_2d,...] [--laser-scans N]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common import DATA, steady_allocator, with_point_noise  # noqa: E402
from rangereg_ros import messages  # noqa: E402
from rangereg_ros.cli import parse_sets  # noqa: E402
from rangereg_ros.bag import cloud_message, typestore  # noqa: E402
from rangereg_ros.cli.simulate import TIME_CONVENTIONS, time_column  # noqa: E402
from rangereg_ros.core.geometry import transform_error  # noqa: E402
from rangereg_ros.core.io import read_cloud  # noqa: E402
from rangereg_ros.core.kernels import warm_up  # noqa: E402
from rangereg_ros.odometry.node_config import node_configs  # noqa: E402
from rangereg_ros.odometry.offline import InputScan, run_pipeline  # noqa: E402
from rangereg_ros.sim.simulate import make_sequence, sweep_stamp_offset  # noqa: E402
from rangereg_ros.eval.trajectory import evaluate, Trajectory  # noqa: E402

# (scene, swept, sensor): VLP-16 (29,000 points a scan) and HDL-64E (115,000 on the street)
SEQUENCES = [(scene, sweep, sensor) for sensor in ('vlp16', 'hdl64')
             for scene, sweep in (('street', False), ('street', True), ('indoor', False),
                                  ('indoor', True))]


def sequence_name(scene: str, sweep: bool, sensor: str) -> str:
    """Row name: ``street``, ``street_swept``, ``street_64``, ``street_64_swept``, ..."""
    return scene + ('_64' if sensor == 'hdl64' else '') + ('_swept' if sweep else '')


LASER_LOGS = ('intel', 'fr079', 'mit-csail')


def simulated(scene: str, sweep: bool, frames: int, sensor: str = 'vlp16'):
    seq = make_sequence(scene, sensor, frames=frames, sweep=sweep, seed=0)
    scans = [InputScan(s.index, s.stamp, s.points, s.times, str(s.index))
             for s in seq.scans()]
    stamps, poses = seq.ground_truth()
    return scans, Trajectory(poses, stamps)


def overrides(scene: str, sweep: bool):
    o = {'max_range': 100.0 if scene == 'street' else 30.0}
    if sweep:
        o['deskew'] = True
    return o


def convention_scans(seq, scans, convention: str):
    """Re-stamp, encode as ``convention`` writes them and decode the swept scans."""
    ts = typestore('ros2')
    off = sweep_stamp_offset(seq.sensor, TIME_CONVENTIONS[convention][4])
    out = []
    for s in scans:
        name, values = time_column(s.times - off, s.stamp + off, convention)
        cols = {'x': s.points[:, 0].astype(np.float32), 'y': s.points[:, 1].astype(np.float32),
                'z': s.points[:, 2].astype(np.float32), name: values}
        d = messages.cloud_to_points(cloud_message(ts, s.stamp + off, 'velodyne', cols))
        out.append(InputScan(s.index, d.stamp_s, d.points, d.times, str(s.index)))
    return out


def convention_rows(frames: int, preset: str, conventions, draws: int = 0):
    """
    Print ours and kiss-icp's rows for the swept street in each time convention.

    With ``draws`` > 0 each convention also runs on that many copies of the sweeps with
    10 um of noise on every point (far below the sensor's), and a summary line gives the
    mean and range of each convention's drift over the draws: the odometry amplifies
    float-level differences, so one draw per convention cannot tell an encoding's effect
    from that noise.
    """
    seq = make_sequence('street', 'vlp16', frames=frames, sweep=True, seed=0)
    base = list(seq.scans())
    sim = seq.simulator
    drifts = {}
    for k in range(draws + 1):
        scans = base if k == 0 else list(with_point_noise(base, k, 1e-5))    # 10 um
        for note in _convention_draw(seq, scans, sim, preset, conventions, k, drifts):
            yield note
    if draws:
        means = {c: float(np.mean(v)) for c, v in drifts.items()}
        for c, v in drifts.items():
            print(f'# {c:<14} ours drift over {len(v)} draws: mean {means[c]:.3f} %, '
                  f'{min(v):.3f}-{max(v):.3f} %')
        spread = max(means.values()) / max(min(means.values()), 1e-12)
        print(f'# conventions: mean drifts {min(means.values()):.3f}-'
              f'{max(means.values()):.3f} %, spread {spread:.2f}x')


def _convention_draw(seq, base, sim, preset, conventions, draw, drifts):
    for conv in conventions:
        t0 = time.monotonic()
        scans = convention_scans(seq, base, conv)
        res = run_one(scans, preset, {'max_range': 100.0}, crosscheck=True)
        stamps = np.array(res.stamps)
        ev = evaluate(Trajectory(np.array(res.poses), stamps),
                      Trajectory(sim.pose_at(stamps), stamps))
        last = {round(s.stamp_s, 9): s.stamp_s + float(s.times.max()) for s in scans}
        kst = np.array([last[round(t, 9)] for t in res.kiss_stamps])
        kev = evaluate(Trajectory(np.array(res.kiss_poses), kst),
                       Trajectory(sim.pose_at(kst), kst))
        name = f'swept:{conv}' + (f'#{draw}' if draw else '')
        drifts.setdefault(conv, []).append(ev.drift['translation_pct'])
        print(fmt_row(name, preset, ev, res.ms_per_scan, res.kiss_ms_per_scan, len(res.poses)))
        print(fmt_row(name, 'kiss-icp', kev, res.kiss_ms_per_scan, res.kiss_ms_per_scan,
                      len(res.kiss_poses)))
        sys.stdout.flush()
        yield f'{name}: {ev.drift["note"]}; {TIME_CONVENTIONS[conv]} ' \
              f'({time.monotonic() - t0:.0f} s)'


#: ``--set KEY=VALUE`` overrides, applied to every run of ours on top of the row's own
EXTRA: dict = {}


def run_one(scans, preset: str, ovr, crosscheck: bool):
    configs = node_configs(preset, {**ovr, **EXTRA})
    return run_pipeline(iter(scans), configs, crosscheck=crosscheck, on_skip=lambda m: None)


PAIR_REPEATS = 5


def pair_spread(name: str, scans, preset: str, T_ref, shifts: int = 12) -> str:
    """
    The pair's error over shifted voxel grids: one pair is one draw of the sampling.

    Both clouds are moved by the same random offset (< 0.5 m per axis) before the run, which
    moves every voxel boundary but not the true relative pose (conjugated by the offset).
    """
    rng = np.random.default_rng(0)
    err = []
    for _ in range(shifts):
        S = np.eye(4)
        S[:3, 3] = rng.uniform(-0.5, 0.5, 3)
        moved = [InputScan(s.index, s.stamp_s, s.points + S[:3, 3], None, s.name)
                 for s in scans]
        res = run_one(moved, preset, {'max_range': 100.0}, crosscheck=False)
        dt, dr = transform_error(res.poses[-1], S @ T_ref @ np.linalg.inv(S))
        err.append((dt, np.degrees(dr)))
    e = np.array(err)
    return (f'{name}: {preset} over {shifts} shifted voxel grids: median '
            f'{np.median(e[:, 0]):.3f} m / {np.median(e[:, 1]):.3f} deg, worst '
            f'{e[:, 0].max():.3f} m / {e[:, 1].max():.3f} deg; ms/scan: fastest of '
            f'{PAIR_REPEATS} runs')


def _outdoor_pair():
    d = DATA / 'koide3_gicp_outdoor_pair'
    return (read_cloud(d / '251370668.pcd').points, read_cloud(d / '251371071.pcd').points,
            np.loadtxt(d / 'T_target_source.txt'))


def _car_pair():
    """libpointmatcher's car pair: p_400 = gT_401 p_401 (its PROVENANCE.md)."""
    d = DATA / 'libpointmatcher_car_pair'
    row = (d / 'carCloudList.csv').read_text().splitlines()[2].split(',')
    return (np.loadtxt(d / 'car_cloud400.csv', delimiter=',', skiprows=1)[:, :3],
            np.loadtxt(d / 'car_cloud401.csv'),
            np.array([float(v) for v in row[1:]]).reshape(4, 4))


# the real pairs of the shared data: (loader of target, source, T_target_source; its note)
REAL_PAIRS = {
    'outdoor_pair': (_outdoor_pair, "error of the second pose vs small_gicp's reference "
                     "T_target_source (not survey ground truth; it and fast_gicp's differ by "
                     '1.9 cm / 0.23 deg)'),
    'car_pair': (_car_pair, "error vs carCloudList.csv's gT (a reference pose, likely from "
                 "ICP, not independent ground truth; cloud 400's pose was perturbed by its "
                 'authors)'),
}


def pair_rows(name: str, target, source, T_ref, presets) -> list:
    """Print a two-scan real pair's rows (each preset, then kiss-icp); returns its notes."""
    scans = [InputScan(0, 0.0, target, None, 'target'),
             InputScan(1, 0.1, source, None, 'source')]
    kiss, notes = None, []
    for i, preset in enumerate(presets):
        # two scans time nothing reliably: the fastest of PAIR_REPEATS runs, each method
        runs = [run_one(scans, preset, {'max_range': 100.0}, crosscheck=(i == 0))
                for _ in range(PAIR_REPEATS)]
        res = runs[0]
        ms = min(r.ms_per_scan for r in runs)
        dt, dr = transform_error(res.poses[-1], T_ref)
        if i == 0:
            kdt, kdr = transform_error(res.kiss_poses[-1], T_ref)
            kiss = ((kdt, np.degrees(kdr)), min(r.kiss_ms_per_scan for r in runs))
        print(fmt_row(name, preset, (dt, np.degrees(dr)), ms, kiss[1], len(res.poses)))
        if i == 0:
            notes.append(pair_spread(name, scans, preset, T_ref))
    print(fmt_row(name, 'kiss-icp', kiss[0], kiss[1], kiss[1], 2))
    return notes


def fmt_row(seq, method, ev_or_pair, ms, kiss_ms, n):
    ratio = ms / kiss_ms if kiss_ms and np.isfinite(kiss_ms) else float('nan')
    if isinstance(ev_or_pair, tuple):
        dt, dr = ev_or_pair
        return (f'{seq:<18} {method:<18} {n:>7} {"pair: %.3f m / %.3f deg" % (dt, dr):>28} '
                f'{"":>10} {ms:>8.1f} {ratio:>6.2f}')
    d = ev_or_pair.drift
    return (f'{seq:<18} {method:<18} {n:>7} {d["translation_pct"]:>9.3f} % '
            f'{d["rotation_deg_per_100m"]:>8.3f} d/100m {ev_or_pair.ate_aligned["rmse"]:>10.4f} '
            f'{ms:>8.1f} {ratio:>6.2f}')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--frames', type=int, default=130)
    ap.add_argument('--presets', default='lidar_odometry,default')
    ap.add_argument('--sequences', default='all',
                    help='comma list of street,street_swept,indoor,indoor_swept, the same with '
                    '_64 after the scene (HDL-64E: street_64, street_64_swept, ...), '
                    'outdoor_pair,car_pair,intel_2d,fr079_2d,mit-csail_2d')
    ap.add_argument('--laser-scans', type=int, default=3000,
                    help='scans of each real 2-D log (the *_2d rows; 0: all)')
    ap.add_argument('--conventions', default='all',
                    help='time conventions of the swept street rows: all, none or a comma '
                    f'list of {",".join(TIME_CONVENTIONS)}')
    ap.add_argument('--convention-draws', type=int, default=0, metavar='K',
                    help='also run each convention on K copies of the sweeps with 10 um of '
                    'point noise and print the mean drift per convention')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='parameter override for every run of ours (repeatable)')
    args = ap.parse_args()
    EXTRA.update(parse_sets(args.set))
    conventions = [] if args.conventions == 'none' else list(TIME_CONVENTIONS) \
        if args.conventions == 'all' else args.conventions.split(',')
    unknown = [c for c in conventions if c not in TIME_CONVENTIONS]
    if unknown:
        ap.error(f'unknown time convention(s) {", ".join(unknown)}')
    presets = [p for p in args.presets.split(',') if p]
    # numba's kernels load from the disk cache on first use, as kiss-icp's library does at
    # import: load them before the first timed scan (0.2-0.4 s, 2-3 ms a scan of the first row)
    warm_up()
    wanted = None if args.sequences == 'all' else set(args.sequences.split(','))
    head = (f'{"sequence":<18} {"method":<18} {"aligned":>7} {"drift":>11} {"rot. drift":>15} '
            f'{"ATE [m]":>10} {"ms/scan":>8} {"ratio":>6}')
    print(head)
    print('-' * len(head))
    notes = []
    for scene, sweep, sensor in SEQUENCES:
        name = sequence_name(scene, sweep, sensor)
        if wanted is not None and name not in wanted:
            continue
        t0 = time.monotonic()
        scans, gt = simulated(scene, sweep, args.frames, sensor)
        ovr = overrides(scene, sweep)
        kiss = None
        rows = []
        for i, preset in enumerate(presets):
            res = run_one(scans, preset, ovr, crosscheck=(i == 0))
            est = Trajectory(np.array(res.poses), np.array(res.stamps))
            if i == 0:
                kiss = (Trajectory(np.array(res.kiss_poses), np.array(res.kiss_stamps)),
                        res.kiss_ms_per_scan)
            rows.append((preset, evaluate(est, gt), res.ms_per_scan, len(res.poses)))
        kev = evaluate(kiss[0], gt)
        for preset, ev, ms, n in rows:
            print(fmt_row(name, preset, ev, ms, kiss[1], n))
        print(fmt_row(name, 'kiss-icp', kev, kiss[1], kiss[1], len(kiss[0])))
        notes.append(f'{name}: {rows[0][1].drift["note"]} ({time.monotonic() - t0:.0f} s)')
        sys.stdout.flush()
    if conventions:
        notes += list(convention_rows(args.frames, presets[0], conventions,
                                      args.convention_draws))
    for name, (load, note) in REAL_PAIRS.items():
        if wanted is None or name in wanted:
            target, source, T_ref = load()
            notes += pair_rows(name, target, source, T_ref, presets) + [f'{name}: {note}']
    laser = [f'{log}_2d' for log in LASER_LOGS if wanted is None or f'{log}_2d' in wanted]
    if laser:
        from laser_2d import real_log, reference_of         # noqa: E402 (bench/laser_2d.py)
        print()
        print('real 2-D laser logs (planar_2d defaults; no ground truth: agreement with the '
              "log's wheel odometry over 1 s windows; intel and fr079: the SLAM benchmark's "
              'local relations, laser and wheels)')
        print('log        prior                    aligned     ms/scan (wall cpu)  vs wheels '
              'over 1 s: trans median / p95 [m]  rot median / p95 [deg]')
        for name in laser:
            reference = reference_of(name[:-3])
            for use_wheels in (True, False):
                print(real_log(name[:-3], args.laser_scans, use_wheels, reference=reference),
                      flush=True)
        notes.append('*_2d: kiss-icp does not take 2-D scans; the references are the wheel '
                     'odometry (it drifts, and fr079\'s logged poses move forward while the '
                     "robot reverses) and, for intel and fr079, the benchmark's relations "
                     '(Kuemmerle et al. 2009) among the scans run')
    print()
    print('ratio = ms/scan / kiss-icp ms/scan (same process, same scans). kiss-icp voxel = '
          'max_range / 100.')
    for n in notes:
        print('note: ' + n)
    return 0


if __name__ == '__main__':
    steady_allocator()          # peers run in this process: the same malloc for all
    sys.exit(main())
