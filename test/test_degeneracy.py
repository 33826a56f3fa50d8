"""
Degenerate scenes: the odometry keeps the motion prior along what a scan cannot see.

A corridor (3-D: a tunnel of two walls, floor and ceiling; 2-D: two parallel walls) is ray
cast by hand (no simulator), 1 cm range noise. Along the corridor nothing constrains the
pose, so ICP slides there (here it sticks to the map, losing the motion); with
``degeneracy.threshold`` the pose keeps the prediction's component along the corridor and
ICP's across it, and diagnostics say so. A well-constrained scene (the simulated hall) is
unaffected.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from rangereg_ros.cli.main import main as cli_main
from rangereg_ros.core.io import write_ply
from rangereg_ros.core.types import ConfigError
from rangereg_ros.odometry import PipelineConfig, ScanPipeline
from rangereg_ros.odometry.diagnostics import diagnose, Thresholds, WARN
from rangereg_ros.odometry.node_config import node_configs, ParameterSchema
from rangereg_ros.sim.simulate import make_sequence

SPEED = 1.5         # m/s along x
RATE = 10.0         # scans per second
REST = 4            # scans standing still first
TUNNEL = 50.0       # degeneracy.threshold for tunnels (3-D presets default to 0, off)


def raycast(origin, lo, hi, elevations_deg, azimuth_step_deg, rng, noise=0.01,
            max_range=20.0):
    """
    Return the returns (sensor frame, axes of the world's) from inside an axis-aligned box.

    ``lo``/``hi`` bound the free space per axis (``None``: no surface there).
    """
    el = np.radians(np.asarray(elevations_deg, dtype=float))
    az = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))
    E, A = np.meshgrid(el, az)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    hits = []
    with np.errstate(divide='ignore', invalid='ignore'):
        for axis in range(3):
            for bound in (lo[axis], hi[axis]):
                if bound is not None:
                    hits.append((bound - origin[axis]) / d[:, axis])
    t = np.stack(hits, axis=1)
    t[~(t > 0)] = np.inf
    r = t.min(axis=1)
    r = r + noise * rng.standard_normal(r.shape)
    keep = r < max_range
    return d[keep] * r[keep, None]


def tunnel_scan(x, rng):
    """Scan with a VLP-16-like sensor (16 beams, 0.5 deg) 1 m up in a 3 m x 3 m tunnel."""
    return raycast(np.array([x, 0.0, 1.0]), (None, -1.5, 0.0), (None, 1.5, 3.0),
                   np.arange(-15.0, 16.0, 2.0), 0.5, rng)


def corridor_2d(x, rng):
    """Scan with a 2-D laser (0.5 deg, 360 deg) between two walls 2 m apart; (N, 2)."""
    return raycast(np.array([x, 0.0, 0.0]), (None, -1.0, None), (None, 1.0, None),
                   [0.0], 0.5, rng)[:, :2]


def pose(x, y=0.0):
    T = np.eye(4)
    T[0, 3], T[1, 3] = x, y
    return T


def truth(k):
    """Along-tunnel position of scan ``k``: at rest for the first scans, then SPEED."""
    return SPEED * max(k - REST, 0) / RATE


def run(scan, preset, threshold, frames, rng_seed=0, guesses=None, **pipe):
    """
    Track a robot that stands for ``REST`` scans, then drives along x at constant velocity.

    Its first moving scan is predicted from its true pose (wheel odometry would do; a stream
    cannot observe a motion that starts inside a corridor), later ones by the constant-
    velocity prior. ``guesses`` maps a scan index to another external guess.
    """
    rng = np.random.default_rng(rng_seed)
    overrides = {'max_range': 20.0, **pipe}
    if threshold is not None:          # None: the preset's
        overrides['degeneracy.threshold'] = threshold
    configs = node_configs(preset, overrides)
    pipeline = ScanPipeline(configs.registration, configs.pipeline)
    guesses = dict(guesses or {})
    guesses.setdefault(REST + 1, pose(truth(REST + 1)))
    return [pipeline.process(scan(truth(k), rng), k / RATE, guess_T_odom_sensor=guesses.get(k))
            for k in range(frames)]


def along_error(results):
    return np.array([r.T_odom_sensor[0, 3] - truth(i) for i, r in enumerate(results)])


@pytest.fixture(scope='module')
def tunnel():
    return {'off': run(tunnel_scan, 'lidar_odometry', 0.0, 24),
            'on': run(tunnel_scan, 'lidar_odometry', TUNNEL, 24)}


def test_a_tunnel_scan_keeps_the_prior_along_the_tunnel(tunnel):
    free, kept = tunnel['off'], tunnel['on']
    # without: ICP sticks to the map along the tunnel and loses the motion
    assert np.abs(along_error(free)).max() > 1.0
    assert all(not r.degenerate_directions and r.degeneracy_ratio == 0.0 for r in free)
    # with: the pose keeps the constant-velocity prediction along the tunnel (the velocity
    # it had when the motion started) and ICP's correction across it
    assert np.abs(along_error(kept)).max() < 0.2
    for r in kept[REST + 2:]:
        # the ratio varies 40-150 from scan to scan here; once it reached the threshold, the
        # direction takes the whole motion from the prior while it stays above half of it
        assert r.degeneracy_ratio > 0.5 * TUNNEL and len(r.degenerate_directions) == 1
        x, y, z, share = r.degenerate_directions[0]
        assert x > 0.99 and share == 1.0
        assert r.T_odom_sensor[0, 3] == pytest.approx(r.initial_guess[0, 3], abs=1e-3)
        assert abs(r.T_odom_sensor[1, 3]) < 0.01 and abs(r.T_odom_sensor[2, 3] - 0.0) < 0.01


def nanometre_draw(scan, draw):
    """``scan`` with every point moved by N(0, 1 nm) per axis (as bench/degeneracy_draws.py)."""
    g = np.random.default_rng(1000 + draw)
    return lambda x, rng: (lambda p: p + g.normal(0.0, 1e-9, p.shape))(scan(x, rng))


def test_the_tunnel_holds_over_nanometre_draws():
    """
    Not one lucky draw: the outcome is chaotic, so the same tunnel is run 16 times.

    The robot at rest slides along the tunnel on its second scan (a one-scan map, a ratio
    below the threshold, a partial share); the motion prior must not keep that slide as a
    velocity once the direction latches. 14 of these 16 hold (draws 8 and 13 fail); with
    the slide kept as a velocity 10 did (draws 2, 8, 11, 12, 13 and 16 failed;
    bench/degeneracy_draws.py --draws 32: 26 against 18 of 32).
    """
    held = [np.abs(along_error(run(nanometre_draw(tunnel_scan, d), 'lidar_odometry', TUNNEL,
                                   24))).max() < 0.2 for d in range(1, 17)]
    # midway between the two: float paths differ between CPUs, and the draws are chaotic
    assert sum(held) >= 12, held


def test_a_partial_share_keeps_the_predicted_motion_along_it():
    """The motion the prior carries on: the prediction's along a partly weak direction."""
    configs = node_configs('lidar_odometry', {'degeneracy.threshold': TUNNEL})
    p = ScanPipeline(configs.registration, configs.pipeline)
    p.pose = pose(1.0)
    guess = pose(1.15, 0.0)                   # the prediction: 0.15 m along x
    delta = pose(0.14, 0.02)                  # ICP's pose moved 0.14 along x, 0.02 along y
    weak = ((1.0, 0.0, 0.0, 0.4),)            # x weak, share 0.4
    out = p._prior_motion_where_partial(delta, guess, weak)
    assert out[0, 3] == pytest.approx(0.15) and out[1, 3] == pytest.approx(0.02)
    assert np.array_equal(out[:3, :3], delta[:3, :3])
    for full_or_none in (((1.0, 0.0, 0.0, 1.0),), ((1.0, 0.0, 0.0, 0.0),), ()):
        assert np.array_equal(p._prior_motion_where_partial(delta, guess, full_or_none), delta)


def test_diagnostics_name_the_weak_direction(tunnel):
    d = diagnose(tunnel['on'][-1], Thresholds())
    assert d.level == WARN
    assert 'degenerate along x (corridor): pose from the motion prior' in d.message
    assert d.values['degenerate_directions'] == 'x'
    assert d.values['degeneracy_ratio'] > 100.0
    # the core's own flag does not warn once the pipeline has analysed the scan
    assert 'degenerate geometry' not in d.message


def test_a_perturbed_prior_is_kept_along_and_corrected_across():
    # an external guess (e.g. wheel odometry) 0.2 m ahead and 5 cm to the side
    k = REST + 6
    guess = {k: pose(truth(k) + 0.2, 0.05)}
    kept = run(tunnel_scan, 'lidar_odometry', TUNNEL, k + 1, guesses=guess)[-1]
    assert kept.T_odom_sensor[0, 3] == pytest.approx(truth(k) + 0.2, abs=1e-3)
    assert kept.T_odom_sensor[1, 3] == pytest.approx(0.0, abs=0.01)
    free = run(tunnel_scan, 'lidar_odometry', 0.0, k + 1, guesses=guess)[-1]
    assert abs(free.T_odom_sensor[0, 3] - (truth(k) + 0.2)) > 0.05


def test_a_well_constrained_scene_is_not_touched():
    # the simulated hall of test_core_odometry: walls, pillars, shelves (ratio about 5)
    scans = list(make_sequence('indoor', 'vlp16', frames=8, seed=2).scans())
    poses = {}
    for threshold in (TUNNEL, 0.0):
        configs = node_configs('lidar_odometry', {'max_range': 30.0,
                                                  'degeneracy.threshold': threshold})
        pipeline = ScanPipeline(configs.registration, configs.pipeline)
        results = [pipeline.process(s.points, s.stamp) for s in scans]
        poses[threshold] = np.array([r.T_odom_sensor for r in results])
        if threshold:
            assert all(r.degenerate_directions == () for r in results)
            assert all(0.0 < r.degeneracy_ratio < 25.0 for r in results[1:])
    assert np.array_equal(poses[TUNNEL], poses[0.0])


@pytest.mark.parametrize('reference', ['local_map', 'previous'])
def test_planar_corridor_stays_planar_and_follows_the_prior(reference):
    kept = run(corridor_2d, 'planar_2d', None, 16, reference=reference)
    free = run(corridor_2d, 'planar_2d', 0.0, 16, reference=reference)
    assert np.abs(along_error(kept)).max() < 0.02
    assert np.abs(along_error(free)).max() > 0.3
    for r in kept:
        T = r.T_odom_sensor
        assert T[2, 3] == 0.0 and np.array_equal(T[2, :3], [0.0, 0.0, 1.0])
        assert np.array_equal(T[:2, 2], [0.0, 0.0])
        assert abs(T[1, 3]) < 0.01
    for r in kept[REST + 2:]:
        assert r.degenerate_directions and r.degenerate_directions[0][0] > 0.99
        assert r.degenerate_directions[0][2] == 0.0


def test_threshold_is_a_validated_node_parameter():
    assert PipelineConfig().degeneracy.threshold == 0.0          # 3-D: off unless asked for
    off = PipelineConfig().with_overrides({'degeneracy.threshold': 0})
    assert off.degeneracy.threshold == 0.0
    with pytest.raises(ConfigError, match='degeneracy'):
        PipelineConfig().with_overrides({'degeneracy.threshold': 1.5})
    assert 'degeneracy.threshold' in node_configs('lidar_odometry').pipeline.flatten()
    declared = {p.name: p for p in ParameterSchema('lidar_odometry').specs}
    assert declared['degeneracy.threshold'].default == 0.0        # a ROS parameter of the node
    assert node_configs('planar_2d').pipeline.degeneracy.threshold == 20.0


def test_rangereg_odometry_counts_the_degenerate_scans(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for k in range(6):
        write_ply(tmp_path / f'{k:03d}.ply', tunnel_scan(truth(k), rng))
    assert cli_main(['odometry', str(tmp_path), '--quiet', '--out',
                     str(tmp_path / 'out.tum'), '--set', f'degeneracy.threshold={TUNNEL}']) == 0
    out = capsys.readouterr().out
    assert '6 of 6 scans aligned' in out
    m = re.search(r'(\d) of 6 scans degenerate \((\d) with at least half of the motion along '
                  r'the weak direction from the motion prior; degeneracy.threshold\)', out)
    assert m and int(m.group(1)) >= int(m.group(2)) >= 1
    assert cli_main(['odometry', str(tmp_path), '--quiet', '--out', str(tmp_path / 'off.tum'),
                     '--set', 'degeneracy.threshold=0']) == 0
    assert '0 of 6 scans degenerate (0 with' in capsys.readouterr().out
