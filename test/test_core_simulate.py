"""The simulator's scans lie on its analytic scene, with jitter, noise and sweep motion."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.sim.simulate import make_sequence, Scene, SENSORS, Simulator


def _scene():
    sc = Scene('t')
    sc.plane_normals = np.array([[0.0, 0.0, 1.0]])
    sc.plane_offsets = np.array([0.0])
    sc.plane_refl = np.array([0.3])
    sc.box_centers = np.array([[10.0, 0.0, 1.0]])
    sc.box_half = np.array([[1.0, 2.0, 1.0]])
    sc.box_yaw = np.array([np.pi / 4])
    sc.box_refl = np.array([0.5])
    sc.cyl_xy = np.array([[0.0, -5.0]])
    sc.cyl_radius = np.array([0.5])
    sc.cyl_z = np.array([[0.0, 3.0]])
    sc.cyl_refl = np.array([0.4])
    return sc


def test_raycast_analytic_hits():
    sc = _scene()
    o = np.array([[0.0, 0.0, 1.0]] * 4)
    d = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0], [0, 0, 1.0]])
    r, n, refl = sc.raycast(o, d, 100.0)
    # Box yawed 45 deg: along x, the local coordinate |qx| = cos45 |t - 10| reaches the
    # half size 1 first (|qy| needs 2), so the entry is at t = 10 - 1 / cos45.
    assert r[0] == pytest.approx(10.0 - np.sqrt(2.0), abs=1e-9)
    assert np.allclose(n[0], [-np.sqrt(0.5), -np.sqrt(0.5), 0.0])
    p = o[0] + r[0] * d[0]
    assert sc.surface_distance(p[None])[0] < 1e-9
    assert r[1] == pytest.approx(4.5, abs=1e-9)              # cylinder at y=-5, r=0.5
    assert np.allclose(n[1], [0, 1, 0])
    assert r[2] == pytest.approx(1.0, abs=1e-9)              # ground
    assert np.isinf(r[3]) and refl[3] == 0.0                 # sky


def test_box_hit_distance_exact():
    sc = _scene()
    sc.box_yaw = np.array([0.0])
    r, n, _ = sc.raycast(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]), 100.0)
    assert r[0] == pytest.approx(9.0, abs=1e-12)
    assert np.allclose(n[0], [-1, 0, 0])
    r, _, _ = sc.raycast(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]), 8.0)
    assert np.isinf(r[0])


@pytest.mark.parametrize('scene,sensor,sweep', [('street', 'vlp16', False),
                                                ('street', 'vlp16', True),
                                                ('indoor', 'laser2d', True)])
def test_scans_hit_the_scene(scene, sensor, sweep):
    seq = make_sequence(scene, sensor, frames=4, sweep=sweep, seed=3)
    sim = seq.simulator
    sc = sim.scan(3, sweep=sweep)
    assert sc.points.shape[0] > 0.5 * SENSORS[sensor].num_azimuths * len(
        SENSORS[sensor].elevations_deg)
    sigma = SENSORS[sensor].range_noise
    d = sim.scene.surface_distance(sim.points_in_site(sc, sweep))
    assert np.max(d) < 6 * sigma
    r = np.linalg.norm(sc.points, axis=1)
    assert r.min() >= SENSORS[sensor].min_range and r.max() <= SENSORS[sensor].max_range
    if sweep:
        assert sc.times is not None and sc.times.shape == (sc.points.shape[0],)
        # The sensor really moves during the sweep: one pose for all points fits worse.
        T = sim.trajectory.pose(3 / sim.rate)[0]
        wrong = sim.scene.surface_distance(sc.points @ T[:3, :3].T + T[:3, 3])
        assert np.percentile(wrong, 95) > 2 * np.percentile(d, 95)
    else:
        assert sc.times is None


def test_sweep_times_span_the_period():
    seq = make_sequence('indoor', 'vlp16', frames=2, sweep=True)
    sc = seq.simulator.scan(1, sweep=True)
    assert sc.times.min() >= -0.05 and sc.times.max() <= 0.05
    assert sc.times.max() - sc.times.min() > 0.095


def test_beam_jitter_changes_between_scans():
    seq = make_sequence('indoor', 'vlp16', frames=2, sweep=False)
    sim = seq.simulator
    a = sim.scan(0)
    b = Simulator(sim.scene, sim.sensor, sim.trajectory, seed=99).scan(0)   # same pose
    elev = [np.degrees(np.arctan2(s.points[:, 2], np.hypot(s.points[:, 0], s.points[:, 1])))
            for s in (a, b)]
    ring0 = [e[s.ring == 0].mean() for e, s in zip(elev, (a, b))]
    assert abs(ring0[0] - ring0[1]) > 1e-3 and abs(ring0[0] + 15.0) <= 0.31
    assert a.points.shape != b.points.shape or not np.allclose(a.points, b.points)


def test_ground_truth_frames():
    seq = make_sequence('street', 'vlp16', frames=5)
    stamps, T = seq.ground_truth()
    assert np.allclose(T[0], np.eye(4))
    assert np.allclose(np.diff(stamps), 0.1)
    # REP 103: the vehicle drives along its own +x axis.
    step = np.linalg.inv(T[0]) @ T[1]
    assert step[0, 3] > 0.5 and abs(step[1, 3]) < 0.1 * step[0, 3]
    assert np.allclose(T[:, :3, :3] @ np.transpose(T[:, :3, :3], (0, 2, 1)), np.eye(3))


def test_bad_arguments():
    with pytest.raises(ValueError, match='unknown scene'):
        make_sequence('moon')
    with pytest.raises(ValueError, match='unknown sensor'):
        make_sequence('street', 'radar')
    with pytest.raises(ValueError, match='frames'):
        make_sequence('street', frames=0)
