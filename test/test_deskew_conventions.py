"""
Per-point times in every driver's convention: decoding, bad input, drift, and kiss-icp.

(a) Each convention of ``rangereg simulate --time-convention`` (Ouster ``t`` uint32 ns from
the scan start, Velodyne ``time`` float32 s from the first or to the last firing, Hesai
``timestamp`` float64 absolute s, Livox ``timestamp`` absolute ns, ``stamps``,
``offset_time``) decodes to the true seconds after the header stamp; bad time fields leave
the scan undeskewed with one warning. (b) The same swept motion gives the same trajectory,
at the same instants (the sweeps' middles), and so the same drift whatever the encoding and
wherever the header stamp lies in the sweep; its drift is close to the static scans'. (c) Our
deskewed cloud of a scan is kiss-icp's deskewing of it, moved from kiss-icp's instant (the
last point) to ours (the sweep's middle). Small on purpose: a 1-degree VLP-16, about 25 scans.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from rangereg_ros import messages
from rangereg_ros.bag import cloud_message, typestore
from rangereg_ros.cli.simulate import TIME_CONVENTIONS, time_column
from rangereg_ros.core.geometry import invert, transform_points
from rangereg_ros.eval.trajectory import evaluate, Trajectory
from rangereg_ros.odometry.config import PipelineConfig
from rangereg_ros.odometry.motion import deskew_points, scale_motion
from rangereg_ros.odometry.node_config import node_configs
from rangereg_ros.odometry.offline import InputScan, run_pipeline
from rangereg_ros.odometry.pipeline import ScanPipeline
from rangereg_ros.sim.simulate import make_sequence, SENSORS, sweep_stamp_offset

TS = typestore('ros2')
# 8 Hz and a 0.125 s sweep keep stamps and offsets exact binary fractions (see QUANTUM)
SENSOR = dataclasses.replace(SENSORS['vlp16'], azimuth_res_deg=1.0, period=0.125)
RATE, T0, FRAMES = 8.0, 4096.0, 24
# 2^-9 s = 1953125 ns: a time on this grid is exact in every encoding (float32 s relative,
# float64 s absolute, integer and float64 ns), so every convention hands the pipeline the
# same numbers and any difference in the trajectories would be the decoding's
QUANTUM = 2.0 ** -9
OVERRIDES = {'max_range': 100.0}
STAMP_AT = {'start': 'start', 'end': 'end', 'mid': 'inside'}


@pytest.fixture(autouse=True)
def _fresh_warnings(monkeypatch):
    monkeypatch.setattr(messages, '_WARNED', set())


@pytest.fixture(scope='module')
def swept():
    seq = make_sequence('street', SENSOR, frames=FRAMES, sweep=True, rate=RATE, t0=T0)
    return seq, list(seq.scans())


@pytest.fixture(scope='module')
def static():
    seq = make_sequence('street', SENSOR, frames=FRAMES, sweep=False, rate=RATE, t0=T0)
    return seq, list(seq.scans())


def cloud(points, stamp, columns=None):
    cols = {'x': points[:, 0].astype(np.float32), 'y': points[:, 1].astype(np.float32),
            'z': points[:, 2].astype(np.float32)}
    cols.update(columns or {})
    return cloud_message(TS, stamp, 'velodyne', cols)


def encoded_scans(scans, convention, quantize=False):
    """Re-stamp and encode the default (mid-sweep stamped) scans as ``convention`` writes them."""
    off = sweep_stamp_offset(SENSOR, TIME_CONVENTIONS[convention][4])
    out = []
    for s in scans:
        t = np.round(s.times / QUANTUM) * QUANTUM if quantize else s.times
        name, values = time_column(t - off, s.stamp + off, convention)
        d = messages.cloud_to_points(cloud(s.points, s.stamp + off, {name: values}))
        out.append(InputScan(s.index, d.stamp_s, d.points, d.times, str(s.index)))
    return out


def odometry(seq, scans, **overrides):
    res = run_pipeline(iter(scans), node_configs('lidar_odometry', {**OVERRIDES, **overrides}),
                       on_skip=pytest.fail)
    stamps = np.array(res.stamps)
    ev = evaluate(Trajectory(np.array(res.poses), stamps),
                  Trajectory(seq.simulator.pose_at(stamps), stamps))
    return res, ev


# ------------------------------------------------------------------------------ (a) decoding
@pytest.mark.parametrize('convention', list(TIME_CONVENTIONS))
def test_every_convention_decodes_to_seconds_after_the_stamp(convention):
    name, code, unit, origin, where = TIME_CONVENTIONS[convention]
    stamp = 1.7e9 + 0.123456789
    off = sweep_stamp_offset(SENSOR, where)
    true = np.linspace(-0.0625, 0.0625, 200) - off + 1e-5     # the sweep, after the stamp
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 10
    field, values = time_column(true, stamp, convention)
    assert field == name and values.dtype == np.dtype(code)
    d = messages.cloud_to_points(cloud(pts, stamp, {field: values}))
    assert d.time_field == name and d.points.shape == (200, 3)
    np.testing.assert_allclose(d.times, true, atol=3e-7)          # float64 s at 1.7e9: 2e-7
    assert f'{code} {unit}' in d.time_info and ('absolute' in d.time_info) == (
        origin == 'absolute')
    assert f"sweep's {STAMP_AT[where]}" in d.time_info, d.time_info


@pytest.mark.parametrize('values,unit,origin,stamp_at', [
    (np.arange(0, 100_000_000, 1_000_000, dtype=np.uint32), 'ns', 'stamp', 'start'),  # Ouster
    (np.arange(0, 100_000_000, 1_000_000, dtype=np.uint64) + 1_700_000_000_000_000_000,
     'ns', 'absolute', 'start'),                                          # Livox uint64 ns
    (np.linspace(-1e8, 0, 50), 'ns', 'stamp', 'end'),                     # float64 ns, to end
    (np.linspace(-0.1, 0.0, 50).astype(np.float32), 's', 'stamp', 'end'),   # Velodyne at end
    (1.7e9 - np.linspace(0.1, 0.0, 50), 's', 'absolute', 'end'),          # before the stamp
    (np.linspace(-0.05, 0.05, 50), 's', 'stamp', 'inside'),               # mid-sweep stamp
])
def test_decode_times_finds_type_unit_origin_and_stamp_position(values, unit, origin,
                                                                stamp_at):
    dec = messages.decode_times(values, 1.7e9, 'f', stamp_ns=1_700_000_000_000_000_000)
    assert (dec.unit, dec.origin, dec.stamp_at, dec.problem) == (unit, origin, stamp_at, '')
    span = float(dec.times.max() - dec.times.min())
    assert 0.09 < span < 0.11 and dec.times.min() > -0.11 and dec.times.max() < 0.11


def test_stamp_override_reads_times_from_the_first_or_last_point():
    # Velodyne counting from the first firing while the driver stamps the last packet: the
    # values alone say "stamp at the start"; deskew_stamp: end says otherwise.
    t = np.linspace(0.0, 0.1, 50).astype(np.float32)
    assert messages.decode_times(t, 10.0).stamp_at == 'start'
    end = messages.decode_times(t, 10.0, stamp='end')
    assert end.origin == 'last' and end.stamp_at == 'end'
    np.testing.assert_allclose(end.times, t.astype(float) - float(t[-1]), atol=1e-7)
    # a sensor clock that is not the stamp's: no convention fits, unless told
    boot = 12345.0 + np.linspace(0.0, 0.1, 50)
    assert messages.decode_times(boot, 1.7e9).kind == 'origin'
    start = messages.decode_times(boot, 1.7e9, stamp='start')
    np.testing.assert_allclose(start.times, boot - boot[0], atol=1e-9)


def _unknown_type_cloud(pts, stamp):
    msg = cloud(pts, stamp, {'t': np.zeros(len(pts), np.uint32)})
    msg.fields[-1].datatype = 13            # not a PointField datatype
    return msg


BAD = {
    'unknown type': (_unknown_type_cloud, 'unknown datatype 13'),
    'all equal': (lambda p, s: cloud(p, s, {'time': np.full(len(p), 0.02, np.float32)}),
                  'all 300 values are equal'),
    'no unit': (lambda p, s: cloud(p, s, {'time': np.linspace(0, 5e9, len(p))}),
                'neither in seconds nor in nanoseconds'),
    'float32 absolute s': (lambda p, s: cloud(p, s, {'timestamp': (s + np.linspace(
        0, 0.1, len(p))).astype(np.float32)}), 'equal'),
    'far from the stamp': (lambda p, s: cloud(p, s, {'timestamp': 500.0 + np.linspace(
        0, 0.1, len(p))}), 'neither relative to the header stamp nor near it'),
    'not finite': (lambda p, s: cloud(p, s, {'t': np.full(len(p), np.nan, np.float32)}),
                   'finite'),
}


@pytest.mark.parametrize('case', list(BAD))
def test_bad_time_fields_disable_deskew_with_one_warning_and_the_scan_aligns(swept, case):
    make, words = BAD[case]
    _, scans = swept
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        decoded = [messages.cloud_to_points(make(s.points[:300], 1.7e9 + s.index / RATE))
                   for s in scans[:3]]
    assert all(d.times is None and d.points.shape == (300, 3) for d in decoded)
    mine = [w for w in caught if 'warned once' in str(w.message)]
    assert len(mine) == 1 and words in str(mine[0].message), [str(w.message) for w in caught]
    assert words in decoded[-1].time_info
    configs = node_configs('lidar_odometry', {**OVERRIDES, 'deskew': 'true'})
    pipe = ScanPipeline(configs.registration, configs.pipeline)
    for s, d in zip(scans[:3], decoded):
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            res = pipe.process(d.points, d.stamp_s, times=d.times)     # still aligned
        assert not res.deskewed and res.stamp_s == d.stamp_s


def test_pipeline_warns_once_for_unusable_times_and_still_aligns(swept):
    _, scans = swept
    pipe = ScanPipeline(config=PipelineConfig(max_range=100.0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        for s in scans[:4]:
            res = pipe.process(s.points, s.stamp, times=np.full(len(s.points), 7.0))
            assert not res.deskewed
        # times spanning 4 scan periods, or 5 ns, fit no sweep of this sensor
        for s, span in ((scans[4], 0.5), (scans[5], 5e-9), (scans[6], 0.4)):
            res = pipe.process(s.points, s.stamp, times=np.linspace(0.0, span, len(s.points)))
            assert not res.deskewed and res.registration is not None
        res = pipe.process(scans[7].points, scans[7].stamp, times=scans[7].times)
        assert res.deskewed                                  # good times deskew again
    text = [str(w.message) for w in caught]
    assert len(text) == 2, text
    assert 'all' in text[0] and 'equal' in text[0] and 'scans come every 0.125' in text[1]


def test_deskew_parameter_auto_true_false_and_its_ros_forms(swept):
    _, scans = swept
    for value, mode in ((True, 'true'), (False, 'false'), ('auto', 'auto'), ('true', 'true'),
                        ('False', 'false'), (np.bool_(False), 'false')):
        cfg = node_configs('lidar_odometry', {'deskew': value}).pipeline
        assert cfg.deskew == mode and bool(cfg.deskew) == (mode != 'false')
    assert PipelineConfig().deskew == 'auto' and PipelineConfig(deskew=False).deskew == 'false'
    with pytest.raises(ValueError, match='one of auto, true, false'):
        node_configs('lidar_odometry', {'deskew': 'sometimes'})
    with pytest.raises(ValueError, match='one of auto, start, end'):
        node_configs('lidar_odometry', {'deskew_stamp': 'middle'})
    results = {}
    for mode in ('auto', 'false', 'true'):
        pipe = ScanPipeline(config=PipelineConfig(max_range=100.0, deskew=mode))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            results[mode] = [pipe.process(s.points, s.stamp, times=s.times) for s in scans[:3]]
            res = pipe.process(scans[3].points, scans[3].stamp)         # no times
        assert not res.deskewed
        assert len(caught) == (1 if mode == 'true' else 0), [str(w.message) for w in caught]
    assert all(r.deskewed for r in results['auto'][1:]) and not results['false'][2].deskewed
    for a, b in zip(results['auto'], results['true']):
        np.testing.assert_array_equal(a.T_odom_sensor, b.T_odom_sensor)


def test_time_field_parameter_reaches_the_decoder():
    pts = np.random.default_rng(1).normal(size=(100, 3)) * 10
    t = np.linspace(0.0, 0.1, 100)
    msg = cloud(pts, 50.0, {'time': np.zeros(100, np.float32), 'sweep_ns': (t * 1e9).astype(
        np.uint32)})
    cfg = node_configs('lidar_odometry', {'deskew_time_field': 'sweep_ns'}).pipeline
    d = messages.cloud_to_points(msg, with_times=cfg.deskew)
    assert d.time_field == 'sweep_ns'
    np.testing.assert_allclose(d.times, t, atol=1e-9)
    assert messages.cloud_to_points(msg, with_times=PipelineConfig(deskew=False).deskew
                                    ).times is None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        d = messages.cloud_to_points(msg, time_field='nope')
    assert d.times is None and len(caught) == 1 and "no time field 'nope'" in d.time_info


# ------------------------------------------------------------------------------ (b) drift
def test_sweep_stamp_moves_the_stamps_not_the_points(swept):
    seq, scans = swept
    other = make_sequence('street', SENSOR, frames=3, sweep=True, rate=RATE, t0=T0,
                          sweep_stamp='start')
    sc = other.simulator.scan(2, sweep=True)
    np.testing.assert_array_equal(sc.points, scans[2].points)
    assert sc.stamp == scans[2].stamp - 0.0625
    np.testing.assert_allclose(sc.times, scans[2].times + 0.0625, atol=1e-15)
    assert sc.times.min() >= 0.0
    # the ground truth is the pose at the new stamps, in the same world (the sensor frame at
    # the first sweep's middle, where the odometry's first pose is)
    np.testing.assert_allclose(sc.T_world_sensor, seq.simulator.pose_at([sc.stamp])[0],
                               atol=1e-9)
    np.testing.assert_allclose(other.simulator.pose_at([T0]), [np.eye(4)], atol=1e-12)
    np.testing.assert_allclose(other.ground_truth()[0], [scans[i].stamp - 0.0625
                                                         for i in range(3)])


def test_every_convention_gives_the_same_trajectory_and_drift(swept):
    seq, scans = swept
    runs = {c: odometry(seq, encoded_scans(scans, c, quantize=True)) for c in TIME_CONVENTIONS}
    ref_res, ref_ev = runs['sim']
    drifts = {c: ev.drift['translation_pct'] for c, (_, ev) in runs.items()}
    assert max(drifts.values()) <= 1.1 * min(drifts.values()), drifts
    for c, (res, ev) in runs.items():
        assert len(res.poses) == FRAMES and not res.skipped
        # the poses are at the sweeps' middles, whatever the header stamps say
        np.testing.assert_allclose(res.stamps, ref_res.stamps, atol=1e-6, err_msg=c)
        np.testing.assert_allclose(np.array(res.poses), np.array(ref_res.poses), atol=1e-6,
                                   err_msg=c)
    assert ref_ev.drift['translation_pct'] < 0.5 and ref_ev.ate_aligned['rmse'] < 0.015


def test_swept_drift_is_close_to_the_static_drift(swept, static):
    # the case: Velodyne float32 seconds since the scan start, stamped at the start
    seq, scans = swept
    _, ev_static = odometry(static[0], [InputScan(s.index, s.stamp, s.points, None, '')
                                        for s in static[1]])
    velodyne = encoded_scans(scans, 'velodyne')
    _, ev_on = odometry(seq, velodyne)
    _, ev_off = odometry(seq, velodyne, deskew=False)
    d_static, d_on, d_off = (e.drift['translation_pct'] for e in (ev_static, ev_on, ev_off))
    a_static, a_on, a_off = (e.ate_aligned['rmse'] for e in (ev_static, ev_on, ev_off))
    # measured: drift 0.12 % static, 0.21 % swept, 0.35 % not deskewed; ATE 4.9, 7.9, 25 mm
    assert d_on <= 2 * d_static + 0.05 and a_on <= 1.5 * a_static + 0.002, \
        (d_static, d_on, a_static, a_on)
    assert d_off > d_on and a_off > 2 * a_on, (d_on, d_off, a_on, a_off)


# ------------------------------------------------------------------------------ (c) kiss-icp
def test_deskewed_cloud_matches_kiss_icp_deskewing_of_the_same_scan(swept):
    from kiss_icp.preprocess import Preprocessor
    seq, scans = swept
    sim = seq.simulator
    k = 4
    velodyne = encoded_scans(scans[:k + 1], 'velodyne')
    pipe = ScanPipeline(config=PipelineConfig(max_range=1000.0))
    for s in velodyne[:k]:
        pipe.process(s.points, s.stamp_s, s.times)
    delta, dt = pipe.delta.copy(), pipe.delta_dt
    scan = velodyne[k]
    res = pipe.process(scan.points, scan.stamp_s, scan.times)
    assert res.deskewed and res.num_valid == len(scan.points)
    t = scan.times
    span, mid = float(t.max() - t.min()), 0.5 * float(t.max() + t.min())
    assert res.sweep_offset_s == pytest.approx(mid) and res.stamp_s == scan.stamp_s + mid
    # kiss-icp 1.x: times normalised to [0, 1], deskewed to the last point with the motion
    # over the sweep's span (KissICP feeds last_delta there)
    kiss = Preprocessor(max_range=1000.0, min_range=0.0, deskew=True, max_num_threads=1)
    at_last = kiss.preprocess(scan.points, t, scale_motion(delta, span / dt))
    np.testing.assert_allclose(deskew_points(scan.points, t - t.max(), delta, dt), at_last,
                               atol=1e-9)
    # ... moved to the sweep's middle, our instant, it is our deskewed cloud
    at_mid = transform_points(scale_motion(delta, (t.max() - mid) / dt), at_last)
    np.testing.assert_allclose(res.points, at_mid, atol=1e-9)
    # and both are the scan as the sensor saw it from its pose at the middle (truth)
    site = sim.points_in_site(scans[k], sweep=True)
    T_site_mid = sim.T_site_world @ sim.pose_at([res.stamp_s])[0]
    truth = transform_points(invert(T_site_mid), site)
    err = np.linalg.norm(res.points - truth, axis=1)
    raw = np.linalg.norm(scan.points - truth, axis=1)
    assert np.median(err) < 0.02 and np.median(raw) > 5 * np.median(err), (
        np.median(err), np.median(raw))


def test_node_takes_deskew_as_bool_or_string():
    import rclpy
    from rclpy.parameter import Parameter
    from rangereg_ros.ros.scan_aligner import ScanAligner
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = ScanAligner(context=ctx, namespace='/deskew_test', parameter_overrides=[
            Parameter('deskew', Parameter.Type.BOOL, True)])     # -p deskew:=true
        try:
            assert node.configs.pipeline.deskew == 'true'
            for value, mode in ((False, 'false'), ('auto', 'auto'), ('true', 'true')):
                assert node.set_parameters([Parameter('deskew', value=value)])[0].successful
                assert node.configs.pipeline.deskew == mode
            r = node.set_parameters([Parameter('deskew', value=3)])[0]
            assert not r.successful and node.configs.pipeline.deskew == 'true', r.reason
            assert node.set_parameters([Parameter('deskew_stamp', value='end')])[0].successful
            assert node.configs.pipeline.deskew_stamp == 'end'
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_simulate_odometry_evaluate_in_a_driver_convention(tmp_path):
    import json
    import subprocess
    import sys
    cli = [sys.executable, '-m', 'rangereg_ros.cli.main']
    bag, est = tmp_path / 'bag', tmp_path / 'est.tum'
    for args in (['simulate', str(bag), '--frames', '8', '--sweep', '--time-convention',
                  'ouster', '--quiet'],
                 ['odometry', str(bag), '--out', str(est), '--quiet']):
        r = subprocess.run(cli + args, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    r = subprocess.run(cli + ['simulate', str(tmp_path / 'b2'), '--time-convention', 'ouster'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and 'needs --sweep' in r.stderr
    d = messages.cloud_to_points(next(iter(_bag_clouds(bag))))
    assert d.time_field == 't' and 'u4 ns relative' in d.time_info and 'start' in d.time_info
    stamps = np.loadtxt(est)[:, 0]
    gt = np.loadtxt(bag / 'ground_truth.tum')[:, 0]
    # the poses are at the sweeps' middles, 50 ms after the stamps; the ground truth has both
    assert len(gt) == 16 and np.allclose(stamps, gt[1::2], atol=1e-6)
    r = subprocess.run(cli + ['evaluate', str(est), str(bag / 'ground_truth.tum'), '--json'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ev = json.loads(r.stdout)
    assert ev['num_matched'] == 8 and ev['ate_unaligned_m']['rmse'] < 0.03, ev


def _bag_clouds(bag):
    from rangereg_ros.bag import Bag
    with Bag(bag) as b:
        for conn, _, raw in b.messages(b.connections(['/points'])):
            yield b.deserialize(raw, conn.msgtype)
