"""2-D laser odometry: CARMEN logs (real Radish data), the planar pipeline, its defaults."""

from __future__ import annotations

import bz2

from conftest import DATA_DIR
import numpy as np
import pytest
from rangereg_ros.carmen import monotonic_stamps, pose2d_to_matrix, read_carmen
from rangereg_ros.cli.main import main
from rangereg_ros.core.geometry import invert
from rangereg_ros.core.types import FileFormatError
from rangereg_ros.eval.trajectory import read_tum
from rangereg_ros.odometry.motion import scale_motion
from rangereg_ros.odometry.node_config import node_configs
from rangereg_ros.odometry.offline import input_kind
from rangereg_ros.odometry.pipeline import ScanPipeline
from rangereg_ros.sim.simulate import make_sequence

RADISH = DATA_DIR / 'radish_2d_laser'

LOG = """# CARMEN Logfile
PARAM robot_front_laser_max 80.0 nohost 0
ODOM 0.0 0.0 0.0 0.0 0.0 0.0 10.0 nohost 0.0
FLASER 5 1.0 2.0 81.91 nan 3.0 0.1 0.2 0.3 0.1 0.2 0.3 10.5 nohost 0.5
FLASER 5 1.0 2.0 truncated
ROBOTLASER1 0 -1.5 3.0 0.75 20.0 0.01 0 5 1.0 25.0 1.0 1.0 1.0 0 0.5 0.6 0.7 0.4 0.5 0.6 \
0 0 0 0 0 11.0 nohost 1.0
ODOM 0.1 0.0 0.0 0.0 0.0 0.0 11.5 nohost 1.5
"""


def test_reader_parses_flaser_robotlaser_odom_and_skips_bad_lines(tmp_path):
    path = tmp_path / 'tiny.clf'
    path.write_text(LOG)
    log = read_carmen(path)
    assert log.skipped == 1
    (f,) = log.lasers['FLASER']
    assert f.stamp_s == 10.5 and f.angle_min == -np.pi / 2
    assert f.angle_increment == pytest.approx(np.pi / 4)     # 5 beams: both ends are beams
    assert np.isinf(f.ranges[2]) and np.isinf(f.ranges[3])   # max reading and NaN: no return
    np.testing.assert_allclose(f.laser_pose, [0.1, 0.2, 0.3])
    assert f.points().shape == (3, 2)
    np.testing.assert_allclose(f.points()[0], [0.0, -1.0], atol=1e-12)   # first beam: right
    (r,) = log.lasers['ROBOTLASER1']
    assert (r.angle_min, r.angle_increment, r.max_range) == (-1.5, 0.75, 20.0)
    assert np.isinf(r.ranges[1])                             # beyond its maximum_range
    np.testing.assert_allclose(r.laser_pose, [0.5, 0.6, 0.7])
    np.testing.assert_allclose(log.odom_stamps, [10.0, 11.5])
    assert log.scans()[0] is f                                # the front laser by default
    with pytest.raises(FileFormatError, match='no RLASER messages'):
        log.scans('RLASER')


def test_a_corrected_log_gives_no_wheel_prior(tmp_path):
    # GMapping's *.gfs.log: laser poses are the SLAM estimate (NEFF lines), not the wheels
    from rangereg_ros.odometry.offline import carmen_scans
    path = tmp_path / 'run.gfs.log'
    path.write_text(LOG.replace('FLASER 5 1.0 2.0 truncated\n', 'NEFF 29.5\n'))
    log = read_carmen(path)
    assert log.corrected and log.skipped == 0 and log.counts['NEFF'] == 1
    warnings = []
    total, scans = carmen_scans(path, on_skip=warnings.append)
    assert total == 1 and all(s.odom is None for s in scans)
    assert any('corrected log' in w and 'not used as a prior' in w for w in warnings)
    plain = tmp_path / 'run.clf'
    plain.write_text(LOG)
    assert not read_carmen(plain).corrected
    assert next(carmen_scans(plain, on_skip=warnings.append)[1]).odom is not None


def test_reader_refuses_a_log_without_lasers(tmp_path):
    path = tmp_path / 'odom_only.log'
    path.write_text('ODOM 0 0 0 0 0 0 1.0 nohost 0\n')
    with pytest.raises(FileFormatError, match='no laser scans'):
        read_carmen(path)


def test_monotonic_stamps_repairs_jitter_and_isolated_jumps():
    t = np.array([0.0, 0.2, 0.4, 1.3, 0.6, 0.8, 0.799, 1.0])
    fixed, n = monotonic_stamps(t)
    assert np.all(np.diff(fixed) > 0)
    assert n == 2 and fixed[3] == pytest.approx(0.5) and fixed[6] == pytest.approx(0.9)


def test_real_logs_read_with_their_beam_counts():
    log = read_carmen(RADISH / 'fr079.clf.bz2')
    scans = log.scans()
    assert len(scans) == 4934 and scans[0].ranges.shape == (360,)
    assert scans[0].angle_increment == pytest.approx(np.pi / 360)
    assert log.odom_stamps.shape == (8951,)
    assert np.all(np.diff([s.stamp_s for s in scans]) > 0)


def test_intel_stamps_are_not_monotonic_in_the_file():
    # the reason carmen_scans repairs stamps: the Intel log's ipc stamps jitter
    with bz2.open(RADISH / 'intel.clf.bz2', 'rt') as fh:
        stamps = [float(line.split()[-3]) for line, _ in zip(
            (ln for ln in fh if ln.startswith('FLASER')), range(400))]
    assert np.any(np.diff(stamps) <= 0)
    fixed, n = monotonic_stamps(stamps)
    assert n > 0 and np.all(np.diff(fixed) > 0)


def test_node_parameter_file_applies_its_preset_offline():
    # node_laser_2d.yaml says `preset: planar_2d`: the offline tool must read it as the node
    reg = node_configs('node_laser_2d').registration
    assert reg.dof == 'planar' and reg.metric == 'point_to_plane'
    assert node_configs('node_laser_2d').pipeline.motion_prior_retry == 1.5
    assert node_configs('planar_2d').pipeline.local_map.voxel_size == 0.1


def test_odometry_on_a_real_carmen_log_picks_the_2d_pipeline(tmp_path, capsys):
    path = RADISH / 'fr079.clf.bz2'
    assert input_kind(path) == 'laser_scan'
    out = tmp_path / 'fr079.tum'
    plot = tmp_path / 'fr079.png'
    assert main(['odometry', str(path), '--limit', '250', '--out', str(out), '--quiet',
                 '--plot', str(plot)]) == 0
    assert '250 of 250 scans aligned (0 skipped)' in capsys.readouterr().out
    assert plot.stat().st_size > 10_000
    est = read_tum(out)
    assert len(est) == 250 and np.allclose(est.poses[:, 2, 3], 0.0)   # planar
    # sanity against the log's wheel odometry over 1 s (5 scans): a few cm and degrees
    wheel = pose2d_to_matrix([s.laser_pose for s in read_carmen(path).scans()[:250]])
    dP = np.einsum('nij,njk->nik', invert(est.poses[:-5]), est.poses[5:])
    dW = np.einsum('nij,njk->nik', invert(wheel[:-5]), wheel[5:])
    E = np.einsum('nij,njk->nik', invert(dW), dP)
    assert np.median(np.linalg.norm(E[:, :2, 3], axis=1)) < 0.05
    assert np.median(np.degrees(np.abs(np.arctan2(E[:, 1, 0], E[:, 0, 0])))) < 1.5


def test_a_6dof_preset_is_refused_for_laser_scans(capsys):
    assert main(['odometry', str(RADISH / 'mit-csail.clf.bz2'), '--config', 'lidar_odometry',
                 '--limit', '5', '--quiet']) == 2
    err = capsys.readouterr().err
    assert 'registers in 6 DoF' in err and '--config planar_2d' in err


def test_planar_pipeline_tracks_a_simulated_2d_laser():
    seq = make_sequence('indoor', 'laser2d', frames=120, seed=1)
    stamps, gt = seq.ground_truth()
    cfg = node_configs('planar_2d')
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    est = np.array([pipe.process(s.points[:, :2], s.stamp).T_odom_sensor for s in seq.scans()])
    err = np.linalg.norm(est[:, :2, 3] - gt[:, :2, 3], axis=1)
    assert err.max() < 0.05, f'max position error {err.max():.3f} m'
    yaw = np.arctan2(est[:, 1, 0], est[:, 0, 0]) - np.arctan2(gt[:, 1, 0], gt[:, 0, 0])
    assert np.degrees(np.abs(np.angle(np.exp(1j * yaw)))).max() < 1.0


def test_constant_increment_prior_ignores_stamp_jitter():
    seq = make_sequence('indoor', 'laser2d', frames=6, seed=2)
    scans = list(seq.scans())
    cfg = node_configs('planar_2d', {'motion_prior': 'constant_increment'})
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    jitter = [0.0, 0.1, 0.101, 0.4, 0.41, 0.9]       # logging delays, not the sensor's rate
    for s, t in zip(scans[:3], jitter):
        pipe.process(s.points[:, :2], 100.0 + t)
    np.testing.assert_allclose(pipe.predict(100.0 + jitter[3]), pipe.pose @ pipe.delta)
    cv = node_configs('planar_2d', {'motion_prior': 'constant_velocity'})
    pipe_cv = ScanPipeline(cv.registration, cv.pipeline)
    for s, t in zip(scans[:3], jitter):
        pipe_cv.process(s.points[:, :2], 100.0 + t)
    # the time-scaled prior extrapolates the 1 ms interval 299 times (clipped at 10)
    step = np.linalg.norm((invert(pipe_cv.pose) @ pipe_cv.predict(100.4))[:2, 3])
    assert step > 5 * np.linalg.norm(pipe_cv.delta[:2, 3])


def test_auto_prior_follows_the_stamps_regularity():
    seq = make_sequence('indoor', 'laser2d', frames=8, seed=2)
    scans = list(seq.scans())

    def fed(stamps):
        cfg = node_configs('planar_2d')            # motion_prior: auto, the default
        pipe = ScanPipeline(cfg.registration, cfg.pipeline)
        for s, t in zip(scans, stamps):
            pipe.process(s.points[:, :2], 100.0 + t)
        return pipe

    # logged stamps that bunch (the Intel log: 37 % of intervals jump by > 3x)
    bunched = fed([0.0, 0.1, 0.101, 0.4, 0.41, 0.9, 0.902])
    assert bunched.stamps_jitter
    np.testing.assert_allclose(bunched.predict(101.3), bunched.pose @ bunched.delta)
    # a regular stream with one dropped scan keeps the time-scaled prediction (2 intervals)
    regular = fed([0.0, 0.1, 0.2, 0.3, 0.5, 0.6, 0.7])
    assert not regular.stamps_jitter
    np.testing.assert_allclose(regular.predict(100.9),
                               regular.pose @ scale_motion(regular.delta, 2.0), atol=1e-12)
    assert not np.allclose(regular.predict(100.9), regular.pose @ regular.delta, atol=1e-6)


def test_laser_alone_keeps_track_through_the_intel_logs_crowded_start():
    # scans 100-260 of the Intel log without the wheels: clutter and people round a slowly
    # moving robot; ICP from a constant-velocity prior alone disagreed with the wheels by
    # 1.2 m (95th percentile over 5 scans), with the correlative search by 0.4 m
    log = read_carmen(RADISH / 'intel.clf.bz2')
    scans = log.scans()[100:260]
    stamps, _ = monotonic_stamps([s.stamp_s for s in log.scans()])
    cfg = node_configs('planar_2d')
    assert cfg.pipeline.correlative.mode == 'always'
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    est = np.array([pipe.process(s.points(), t).T_odom_sensor
                    for s, t in zip(scans, stamps[100:260])])
    assert pipe.correlative_searches == len(scans) - 1
    wheel = pose2d_to_matrix([s.laser_pose for s in scans])
    dP = np.einsum('nij,njk->nik', invert(est[:-5]), est[5:])
    dW = np.einsum('nij,njk->nik', invert(wheel[:-5]), wheel[5:])
    E = np.einsum('nij,njk->nik', invert(dW), dP)
    trans = np.linalg.norm(E[:, :2, 3], axis=1)
    rot = np.degrees(np.abs(np.arctan2(E[:, 1, 0], E[:, 0, 0])))
    assert np.median(trans) < 0.04 and np.percentile(trans, 95) < 0.6
    assert np.percentile(rot, 95) < 2.0


def test_the_correlative_window_covers_a_gap_in_the_stream():
    # a motion-prior prediction is off by the change of velocity times the time it bridges:
    # after a 1.5 s gap the search spans window_speed x 1.6 s (keyframe logs, drops), capped
    seq = make_sequence('indoor', 'laser2d', frames=40, seed=1)
    scans = list(seq.scans())
    cfg = node_configs('planar_2d')
    c = cfg.pipeline.correlative
    base = (c.linear_window, np.radians(c.angular_window_deg))
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    for s in scans[:10]:
        pipe.process(s.points[:, :2], s.stamp)
        assert pipe._windows() == pytest.approx(base)
    gap = scans[10].stamp + 1.5                 # the same scan, 1.6 s after the last
    pipe.process(scans[10].points[:, :2], gap)
    lin, ang = pipe._windows()
    assert lin == pytest.approx(c.window_speed * (gap - scans[9].stamp))
    assert np.degrees(ang) == pytest.approx(c.window_turn_rate_deg * (gap - scans[9].stamp))
    # a 10 s gap: the caps (the search's memory grows with the window's square)
    pipe.process(scans[11].points[:, :2], gap + 10.0)
    assert pipe._windows() == pytest.approx((c.window_max, np.radians(c.angular_window_max_deg)))
    # a wheel-odometry guess is not the motion prior: the window stays
    pipe.process(scans[12].points[:, :2], gap + 12.0, guess_T_odom_sensor=pipe.pose)
    assert pipe._windows() == pytest.approx(base)
    fixed = ScanPipeline(cfg.registration, node_configs(
        'planar_2d', {'correlative.window_speed': 0.0,
                      'correlative.window_turn_rate_deg': 0.0}).pipeline)
    for s in scans[:10]:
        fixed.process(s.points[:, :2], s.stamp)
    fixed.process(scans[10].points[:, :2], gap)
    assert fixed._windows() == pytest.approx(base)
