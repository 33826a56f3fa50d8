"""
The node's pipeline offline: scans from a bag or a folder, through :class:`ScanPipeline`.

:func:`open_input` lists the scans of a rosbag2 / ROS 1 bag (decoded by the node's
converters) or of a folder of scan files (read by the core readers); :func:`run_pipeline`
aligns them one after the other, as the node would, optionally with the kiss-icp
cross-check on the same decoded scans. No ROS client library is needed; ``configs`` is the
node's configuration (``.registration``, ``.pipeline``, ``.node``) as the node builds it.
:func:`odometry_run` is one whole run of an input with a configuration (preset and
overrides), evaluated against its ground truth when there is one: ``rangereg odometry``
and each pair of ``rangereg sweep`` are that call.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import re
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple
import warnings

import numpy as np
from rangereg_ros.bag import (bag_topics, is_bag, LASERSCAN, read_poses, read_scans, scan_count,
                              scan_topic)
from rangereg_ros.carmen import is_carmen, monotonic_stamps, pose2d_to_matrix, read_carmen
from rangereg_ros.core.geometry import transform_points
from rangereg_ros.core.io import CLOUD_EXTENSIONS, read_cloud, TEXT_EXTENSIONS
from rangereg_ros.core.types import FileFormatError, RegistrationError
from rangereg_ros.eval.crosscheck import KissIcpCrosscheck
from rangereg_ros.eval.trajectory import Evaluation, evaluate, read_trajectory, Trajectory

from .config import LASER_PRESET, NODE_DEFAULT_PRESET
from .motion import guess_from_increment
from .node_config import Configs, node_configs
from .pipeline import ScanPipeline, ScanResult

SkipCallback = Callable[[str], None]


@dataclass
class InputScan:
    """One scan of the input: points in the sensor frame, optional per-point times."""

    index: int
    stamp_s: float
    points: np.ndarray
    times: Optional[np.ndarray]
    name: str
    error: str = ''          # set (points empty) when the scan could not be read
    odom: Optional[np.ndarray] = None   # 4x4 T_odom_sensor of the wheel odometry at the scan
    log_stamp_s: Optional[float] = None  # the stamp as the log wrote it, where it was repaired


@dataclass
class OdometryRun:
    """Trajectory of one run (ours and optionally kiss-icp's) with timings and counts."""

    stamps: List[float] = field(default_factory=list)
    poses: List[np.ndarray] = field(default_factory=list)
    seconds: List[float] = field(default_factory=list)
    indices: List[int] = field(default_factory=list)        # InputScan.index of each pose
    kiss_stamps: List[float] = field(default_factory=list)
    kiss_indices: List[int] = field(default_factory=list)
    kiss_poses: List[np.ndarray] = field(default_factory=list)
    kiss_seconds: List[float] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    total_input: int = 0

    @property
    def ms_per_scan(self) -> float:
        return 1000.0 * float(np.mean(self.seconds)) if self.seconds else float('nan')

    @property
    def kiss_ms_per_scan(self) -> float:
        return 1000.0 * float(np.mean(self.kiss_seconds)) if self.kiss_seconds else float('nan')


def _warn(msg: str) -> None:
    warnings.warn(msg, stacklevel=3)


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------

#: stems of text files that a folder of text scans holds beside them and that are no scans
_METADATA_NAME = re.compile(r'^(poses?|times?|timestamps?|stamps?|calib(ration)?|'
                            r'ground_?truth|gt|tracks?|readme|provenance|metadata)([_.-].*)?$',
                            re.IGNORECASE)


def folder_scans(folder: Path, scan_rate: float) -> Tuple[int, Iterator[InputScan]]:
    """
    List a folder's scans (sorted by name) and read them lazily with the core reader.

    Text files are scans only in a folder of text scans, and there not when their names say
    they are metadata (``poses.txt``, ``times.txt``, ``calib.txt``, ``ground_truth.csv``, ...).

    Scan ``i`` is stamped ``i / scan_rate``; an unreadable file yields an
    :class:`InputScan` with ``error`` set.
    """
    exts = {e.lower() for e in CLOUD_EXTENSIONS}
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts)
    text = {e.lower() for e in TEXT_EXTENSIONS}
    if any(p.suffix.lower() not in text for p in files):
        # binary scans (KITTI .bin, .pcd, .ply): the text files beside them are metadata
        # (poses.txt, times.txt, calib.txt), not scans
        files = [p for p in files if p.suffix.lower() not in text]
    else:
        files = [p for p in files if not _METADATA_NAME.match(p.stem)]
    if not files:
        raise FileFormatError(f'{folder}: no scan files ({", ".join(sorted(exts))})')

    def gen():
        for i, f in enumerate(files):
            try:
                cloud = read_cloud(f)
            except (FileFormatError, OSError, ValueError) as err:
                yield InputScan(i, i / scan_rate, np.zeros((0, 3)), None, f.name,
                                error=f'{f.name}: {err}; skipped')
                continue
            times = None
            for name in ('time', 't', 'timestamp'):
                if name in cloud.fields:
                    times = np.asarray(cloud.fields[name], dtype=float).reshape(-1)
                    break
            yield InputScan(i, i / scan_rate, cloud.points, times, f.name)
    return len(files), gen()


def bag_scans(path: Path, topic: Optional[str], with_times: bool,
              on_skip: SkipCallback = _warn) -> Tuple[int, Iterator[InputScan]]:
    """Count and lazily decode the scans of a bag's scan topic (undecodable ones skipped)."""
    name, total = scan_count(path, topic)

    def gen():
        for s in read_scans(path, name, with_times, on_skip=lambda i, r: on_skip(r)):
            yield InputScan(s.index, s.stamp_s, s.points, s.times, f'{name}[{s.index}]')
    return total, gen()


def carmen_scans(path: Path, topic: Optional[str] = None,
                 on_skip: SkipCallback = _warn) -> Tuple[int, Iterator[InputScan]]:
    """
    Count and lazily yield the 2-D laser scans of a CARMEN log, with their wheel odometry.

    ``topic`` is the laser message name (default: the front laser). The wheel odometry of a
    scan is its laser pose, except in a corrected log (GMapping's ``*.gfs.log``, whose laser
    poses are the SLAM estimate): there it is None, and a warning says so.

    Stamps that do not increase in file order are repaired
    (:func:`rangereg_ros.carmen.monotonic_stamps`) and counted in one warning.
    """
    log = read_carmen(path)
    readings = log.scans(topic)
    stamps, changed = monotonic_stamps([r.stamp_s for r in readings])
    if changed:
        on_skip(f'{path}: {changed} of {len(readings)} scan stamps did not increase in file '
                'order and were repaired')
    name = readings[0].message if readings else 'laser'
    wheel = [r.laser_pose for r in readings]
    if log.corrected:
        on_skip(f'{path}: a corrected log (NEFF lines): its laser poses are a SLAM estimate, '
                'not wheel odometry, and are not used as a prior')
        wheel = [None] * len(readings)

    def gen():
        for i, (r, t, w) in enumerate(zip(readings, stamps, wheel)):
            odom = pose2d_to_matrix(w)[0] if w is not None else None
            yield InputScan(i, float(t), r.points(), None, f'{name}[{i}]', odom=odom,
                            log_stamp_s=None if t == r.stamp_s else r.stamp_s)
    return len(readings), gen()


def input_kind(path, topic: Optional[str] = None) -> str:
    """``laser_scan`` for 2-D laser input (a LaserScan topic, a CARMEN log), else ``points``."""
    p = Path(path).expanduser()
    if is_carmen(p):
        return 'laser_scan'
    if is_bag(p):
        _, msgtype = scan_topic(bag_topics(p), topic, p)
        return 'laser_scan' if msgtype == LASERSCAN else 'points'
    return 'points'


def open_input(path, topic: Optional[str] = None, with_times: bool = True,
               scan_rate: float = 10.0, on_skip: SkipCallback = _warn
               ) -> Tuple[int, Iterator[InputScan]]:
    """Return the scan count and the scans of a bag or a folder of scan files."""
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(2, 'No such file or directory', str(p))
    looks_like_bag = is_bag(p) or p.suffix in ('.bag', '.db3', '.mcap') or (
        p.is_dir() and (any(p.glob('*.db3')) or any(p.glob('*.mcap'))))
    if looks_like_bag:
        return bag_scans(p, topic, with_times, on_skip)
    if is_carmen(p):
        return carmen_scans(p, topic, on_skip)
    if p.is_dir():
        if topic:
            raise ValueError(f'a topic applies to bags, but {p} is a folder of scans')
        if not scan_rate > 0:
            raise ValueError(f'the scan rate must be > 0, got {scan_rate}')
        return folder_scans(p, scan_rate)
    raise FileFormatError(f'{p}: not a bag, a CARMEN log or a folder of scans')


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------

ProgressCallback = Callable[[int, int, OdometryRun], None]
ScanCallback = Callable[[InputScan, ScanResult], None]


class MapCollector:
    """
    Keep a thinned copy of every aligned scan in the odom frame (for a top-view plot).

    Each scan keeps about ``per_scan`` evenly spaced points; whenever the kept points exceed
    ``max_points``, every scan's share is halved (and so is ``per_scan`` from then on).
    """

    def __init__(self, max_points: int = 200_000, per_scan: int = 400) -> None:
        self.max_points, self.per_scan = max_points, per_scan
        self.points: List[np.ndarray] = []
        self.wheel: List[np.ndarray] = []
        self._kept = 0

    def __call__(self, scan: InputScan, res: ScanResult) -> None:
        pts = res.points[::max(1, res.points.shape[0] // self.per_scan)]
        self.points.append(transform_points(res.T_odom_sensor, pts).astype(np.float32))
        self._kept += pts.shape[0]
        if scan.odom is not None:
            self.wheel.append(scan.odom)
        if self._kept > self.max_points:
            self.points = [p[::2] for p in self.points]
            self._kept = sum(p.shape[0] for p in self.points)
            self.per_scan = max(10, self.per_scan // 2)

    def cloud(self) -> np.ndarray:
        """(N, 3) all kept points."""
        return np.concatenate(self.points) if self.points else np.zeros((0, 3), np.float32)


def run_pipeline(scans: Iterable[InputScan], configs, crosscheck: bool = False,
                 total: int = 0, progress: Optional[ProgressCallback] = None,
                 on_skip: SkipCallback = _warn, limit: int = 0,
                 kiss_voxel: Optional[float] = None, use_odometry: bool = True,
                 on_scan: Optional[ScanCallback] = None) -> OdometryRun:
    """
    Process scans with the node's ScanPipeline (and kiss-icp); returns the trajectories.

    With ``use_odometry``, a scan that carries wheel odometry (``InputScan.odom``, e.g. a
    CARMEN log's laser pose) is predicted from the odometry increment since the last aligned
    scan instead of the motion prior, as the node does with ``initial_guess.topic``.
    ``on_scan(scan, result)`` is called for every aligned scan.
    """
    pipe = ScanPipeline(configs.registration, configs.pipeline)
    p = configs.pipeline
    out = OdometryRun()
    kiss = None
    last_odom = None
    for scan in scans:
        if limit and out.total_input >= limit:
            break
        out.total_input += 1
        if scan.error:
            out.skipped.append(scan.error)
            on_skip(scan.error)
            continue
        t0 = time.perf_counter()
        res = None
        try:
            guess = None
            if use_odometry and scan.odom is not None and last_odom is not None \
                    and pipe.pose is not None:
                guess = guess_from_increment(pipe.pose, last_odom, scan.odom)
            res = pipe.process(scan.points, scan.stamp_s, times=scan.times,
                               guess_T_odom_sensor=guess)
            last_odom = scan.odom
        except (ValueError, RegistrationError) as err:
            msg = f'{scan.name} at {scan.stamp_s:.3f} s: {err}; skipped'
            out.skipped.append(msg)
            on_skip(msg)
        if res is not None:
            out.seconds.append(time.perf_counter() - t0)
            out.stamps.append(res.stamp_s)
            out.poses.append(res.T_odom_sensor)
            out.indices.append(scan.index)
            if on_scan is not None:
                on_scan(scan, res)
        # kiss-icp sees every decoded scan, whether or not ours aligned it.
        if crosscheck and scan.points.shape[0] > 0:
            use_t = p.deskew and scan.times is not None
            if kiss is None:
                voxel = kiss_voxel or configs.node.get('crosscheck.voxel_size') or \
                    p.max_range / 100.0
                kiss = KissIcpCrosscheck(max_range=p.max_range, min_range=p.min_range,
                                         voxel_size=voxel, deskew=use_t)
            anchor = res.T_odom_sensor if res is not None else (
                pipe.pose if pipe.pose is not None else pipe.T_initial)
            t1 = time.perf_counter()
            try:
                T, _, _ = kiss.update(scan.points, anchor, scan.times if use_t else None)
            except (RuntimeError, ValueError) as err:
                on_skip(f'{scan.name}: kiss-icp failed ({err})')
                continue
            out.kiss_seconds.append(time.perf_counter() - t1)
            out.kiss_stamps.append(scan.stamp_s)
            out.kiss_indices.append(scan.index)
            out.kiss_poses.append(T)
        if progress is not None:
            progress(out.total_input, total, out)
    return out


# --------------------------------------------------------------------------------------------
# One run of an input with a configuration
# --------------------------------------------------------------------------------------------

@dataclass
class OdometryResult:
    """
    One :func:`odometry_run`: the trajectory, its configuration and its evaluation.

    ``error`` is set (and ``run.poses`` empty) when no scan could be aligned;
    ``evaluation_error`` when there is ground truth but the trajectory could not be
    evaluated against it (e.g. no stamps in common).
    """

    input: str
    kind: str                   # 'points' or 'laser_scan' (:func:`input_kind`)
    preset: str                 # the preset used (the input kind's default when none given)
    configs: Configs
    run: OdometryRun
    total: int                  # scans the input holds
    ground_truth: Optional[Trajectory] = None
    evaluation: Optional[Evaluation] = None
    error: str = ''
    evaluation_error: str = ''

    @property
    def stamps(self) -> np.ndarray:
        return np.array(self.run.stamps, dtype=float)

    @property
    def poses(self) -> np.ndarray:
        return np.array(self.run.poses, dtype=float).reshape(-1, 4, 4)


def default_preset(kind: str) -> str:
    """Return the preset the node and ``rangereg odometry`` use for an input kind."""
    return LASER_PRESET if kind == 'laser_scan' else NODE_DEFAULT_PRESET


def input_configs(path, preset: Optional[str] = None,
                  overrides: Optional[Dict[str, Any]] = None,
                  topic: Optional[str] = None) -> Tuple[str, str, Configs]:
    """
    ``(kind, preset, configs)`` for an input, as the node builds them for its input kind.

    Without ``preset`` the kind's default (:func:`default_preset`); a 6-DoF configuration
    for 2-D laser input raises ValueError.
    """
    kind = input_kind(path, topic)
    preset = preset or default_preset(kind)
    configs = node_configs(preset, overrides or {})
    if kind == 'laser_scan' and configs.registration.dof != 'planar':
        raise ValueError(f'{path} holds 2-D laser scans but the configuration {preset!r} '
                         f'registers in 6 DoF; use --config {LASER_PRESET} (or a preset with '
                         'dof: planar)')
    return kind, preset, configs


def ground_truth(path, gt_file=None) -> Optional[Trajectory]:
    """Read an input's ground truth: ``gt_file`` (TUM/KITTI) or a bag's ``/ground_truth``."""
    if gt_file:
        return read_trajectory(gt_file)
    if is_bag(path):
        topics = bag_topics(path)
        if topics.get('/ground_truth') == 'geometry_msgs/msg/PoseStamped':
            stamps, poses = read_poses(path, '/ground_truth')
            return Trajectory(poses, stamps)
    return None


def odometry_run(path, preset: Optional[str] = None,
                 overrides: Optional[Dict[str, Any]] = None, topic: Optional[str] = None,
                 scan_rate: float = 10.0, limit: int = 0, use_odometry: bool = True,
                 crosscheck: bool = False, gt_file=None, stamped: bool = True,
                 progress: Optional[ProgressCallback] = None, on_skip: SkipCallback = _warn,
                 on_scan: Optional[ScanCallback] = None) -> OdometryResult:
    """
    Run the node's odometry over one input with one configuration, and evaluate it.

    The configuration is built as the node builds it (:func:`input_configs`: ``preset``,
    default by input kind, then the flat ``overrides``), the scans are those of
    :func:`open_input` and go through :func:`run_pipeline`. With ground truth
    (:func:`ground_truth`: ``gt_file`` or a bag's ``/ground_truth``) the trajectory is
    evaluated with :func:`rangereg_ros.eval.trajectory.evaluate`, by stamps (``stamped``)
    or, when neither side has stamps, by index.
    """
    if limit < 0:
        raise ValueError(f'limit must be >= 0, got {limit}')
    kind, preset, configs = input_configs(path, preset, overrides, topic)
    gt = ground_truth(path, gt_file)
    total, scans = open_input(path, topic, configs.pipeline.deskew != 'false', scan_rate,
                              on_skip=on_skip)
    run = run_pipeline(scans, configs, crosscheck, total=total, progress=progress,
                       on_skip=on_skip, limit=limit, use_odometry=use_odometry,
                       on_scan=on_scan)
    out = OdometryResult(str(path), kind, preset, configs, run, total, gt)
    if not run.poses:
        out.error = f'{path}: no scan could be processed ({len(run.skipped)} skipped)'
    elif gt is not None:
        est = Trajectory(out.poses, out.stamps if stamped or gt.stamps is not None else None)
        try:
            out.evaluation = evaluate(est, gt)
        except ValueError as err:
            out.evaluation_error = str(err)
    return out
