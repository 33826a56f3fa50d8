"""Correlative scan matching (core/correlative.py) and its use in the planar pipeline."""

from __future__ import annotations

import numpy as np
import pytest
from rangereg_ros.core.correlative import (correlative_match, LikelihoodGrid, matrix2d,
                                           pose2d)
from rangereg_ros.core.geometry import invert, transform_points
from rangereg_ros.odometry.node_config import node_configs, ParameterSchema
from rangereg_ros.odometry.pipeline import ScanPipeline


def room(n: int = 120) -> np.ndarray:
    """Walls of a 10 x 7 m room, a pillar and a slanted cabinet: (M, 2)."""
    t = np.linspace(0.0, 1.0, n)
    parts = [np.c_[10 * t - 5, np.full(n, -3.0)], np.c_[10 * t - 5, np.full(n, 4.0)],
             np.c_[np.full(n, -5.0), 7 * t - 3], np.c_[np.full(n, 5.0), 7 * t - 3],
             np.c_[2 * t + 1, 1.5 * t - 1], np.c_[np.full(n // 4, -2.0), 0.6 * t[::4] + 1]]
    return np.vstack(parts)


def scan_at(T: np.ndarray, rng, n: int = 300, noise: float = 0.01) -> np.ndarray:
    """N room points seen from the planar pose T, in the sensor frame, with noise."""
    pts = room(400)
    pts = pts[rng.choice(len(pts), n, replace=False)] + rng.normal(0.0, noise, (n, 2))
    return transform_points(invert(T), np.c_[pts, np.zeros(n)])[:, :2]


def test_likelihood_table_is_one_on_the_map_and_zero_beyond_three_sigma():
    line = np.c_[np.linspace(0.0, 4.0, 401), np.zeros(401)]
    grid = LikelihoodGrid(line, resolution=0.02, sigma=0.1)
    values = grid.lookup(np.array([[2.0, 0.0], [2.0, 0.1], [2.0, 0.2], [2.0, 0.35],
                                   [100.0, 0.0]]))
    assert values[0] == pytest.approx(1.0)
    assert values[1] == pytest.approx(np.exp(-0.5), abs=0.03)
    assert values[2] == pytest.approx(np.exp(-2.0), abs=0.03)
    assert values[3] == 0.0 and values[4] == 0.0              # beyond 3 sigma; off the grid
    assert grid.score(np.eye(4), line) == pytest.approx(1.0)


@pytest.mark.parametrize('factor', [2, 3, 8])
def test_coarse_table_is_the_maximum_over_its_block(factor):
    grid = LikelihoodGrid(np.random.default_rng(0).uniform(-3, 3, (200, 2)), 0.05, 0.08)
    coarse = grid.coarse(factor)
    assert coarse.shape == grid.shape
    rng = np.random.default_rng(1)
    for i, j in zip(rng.integers(0, grid.shape[0], 300), rng.integers(0, grid.shape[1], 300)):
        assert coarse[i, j] == grid.table[i:i + factor, j:j + factor].max()


def test_search_finds_a_pose_far_from_the_guess_as_the_flat_search_does():
    rng = np.random.default_rng(2)
    truth = matrix2d(0.37, -0.28, np.radians(14.0))
    scan = scan_at(truth, rng)
    grid = LikelihoodGrid(room(), 0.05, 0.1)
    bnb = correlative_match(grid, scan, np.eye(4), 0.5, np.radians(20), np.radians(0.5), 8)
    x, y, th = bnb.pose
    assert abs(x - 0.37) <= 0.05 and abs(y + 0.28) <= 0.05
    assert abs(np.degrees(th) - 14.0) <= 0.5
    flat = correlative_match(grid, scan, np.eye(4), 0.5, np.radians(20), np.radians(0.5), 1)
    # branch and bound is exact: the flat search's optimum score, at a fraction of its work
    assert bnb.score == pytest.approx(flat.score, abs=1e-6) and bnb.score > 0.8
    assert bnb.evaluated < bnb.exhaustive / 10
    assert flat.exhaustive == bnb.exhaustive == 81 * 21 * 21


def test_extra_pose_widens_the_window_to_contain_it():
    rng = np.random.default_rng(3)
    truth = matrix2d(1.2, 0.0, np.radians(-30.0))
    scan = scan_at(truth, rng)
    grid = LikelihoodGrid(room(), 0.05, 0.1)
    guess = matrix2d(0.0, 0.0, np.radians(5.0))
    narrow = correlative_match(grid, scan, guess, 0.3, np.radians(5), np.radians(0.5))
    assert abs(np.degrees(narrow.pose[2]) + 30.0) > 20.0     # outside the plain window
    wide = correlative_match(grid, scan, guess, 0.3, np.radians(5), np.radians(0.5),
                             extra=pose2d(truth))
    assert np.abs(wide.pose[:2] - [1.2, 0.0]).max() <= 0.05
    assert abs(np.degrees(wide.pose[2]) + 30.0) <= 0.5


@pytest.mark.parametrize('call, message', [
    (lambda: LikelihoodGrid(np.zeros((0, 2))), 'points has no finite points'),
    (lambda: LikelihoodGrid(np.zeros((5, 4))), r'shape \(N, 2\) or \(N, 3\)'),
    (lambda: LikelihoodGrid(room(), resolution=0.0), 'resolution must be a positive'),
    (lambda: LikelihoodGrid(room(), sigma=float('nan')), 'sigma must be a positive'),
    (lambda: LikelihoodGrid(room(), resolution=1e-4), 'too large'),
    (lambda: LikelihoodGrid(room(), bounds=(50, 50, 60, 60)), 'no reference point'),
    (lambda: correlative_match(LikelihoodGrid(room()), room(), np.eye(4), -1.0),
     'linear_window must be'),
    (lambda: correlative_match(LikelihoodGrid(room()), room(), np.eye(4),
                               angular_step=0.0), 'angular_step must be'),
    (lambda: correlative_match(LikelihoodGrid(room()), room(), np.eye(2)), 'pose2d needs'),
])
def test_bad_input_is_refused_naming_the_problem(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_settings_are_parameters_on_in_planar_2d_and_off_in_3d():
    schema = ParameterSchema('planar_2d')
    for name in ('correlative.mode', 'correlative.linear_window',
                 'correlative.angular_window_deg', 'correlative.coarse_factor',
                 'correlative.prior_weight', 'correlative.include_rest'):
        assert name in schema.by_name
    planar = node_configs('planar_2d').pipeline.correlative
    assert (planar.mode, planar.prior_weight, planar.min_gain) == ('always', 0.05, 0.01)
    assert node_configs('lidar_odometry').pipeline.correlative.mode == 'off'
    with pytest.raises(Exception, match='correlative.mode'):
        node_configs('planar_2d', {'correlative.mode': 'sometimes'})


def test_pipeline_follows_spins_that_start_and_stop_suddenly():
    # standing, then 10 degrees a scan from a standstill (constant velocity predicts no
    # turn), then stopping dead (it predicts 10 more): the window spans the last pose too
    rng = np.random.default_rng(4)
    yaws = np.radians(np.r_[np.zeros(4), 10.0 * np.arange(1, 7), np.full(4, 60.0)])
    truth = [matrix2d(0.2, 0.1, y) for y in yaws]
    cfg = node_configs('planar_2d', {'initial_pose': [0.2, 0.1, 0.0, 0.0, 0.0, 0.0]})
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    est = [pipe.process(scan_at(T, rng, n=250), 0.2 * i).T_odom_sensor
           for i, T in enumerate(truth)]
    yaw_err = [abs(np.degrees(pose2d(invert(T) @ E)[2])) for T, E in zip(truth, est)]
    pos_err = [np.hypot(*(E[:2, 3] - T[:2, 3])) for T, E in zip(truth, est)]
    assert max(yaw_err) < 0.5 and max(pos_err) < 0.03
    assert pipe.correlative_searches == len(truth) - 1     # every scan after the first


def test_search_is_skipped_in_3d_and_when_off():
    rng = np.random.default_rng(5)
    cfg = node_configs('planar_2d', {'correlative.mode': 'off'})
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    for i in range(3):
        pipe.process(scan_at(np.eye(4), rng), 0.1 * i)
    assert getattr(pipe, 'correlative_searches', 0) == 0
    cfg = node_configs('lidar_odometry', {'correlative.mode': 'always'})
    pipe = ScanPipeline(cfg.registration, cfg.pipeline)
    floors = [np.c_[scan_at(np.eye(4), rng, n=400), np.full(400, z)] for z in (0.0, 1.0, 2.0)]
    box = np.vstack(floors + [np.c_[rng.uniform(-4, 4, (600, 2)), np.zeros(600)]])
    for i in range(3):
        pipe.process(box + rng.normal(0.0, 0.005, box.shape), 0.1 * i)
    assert getattr(pipe, 'correlative_searches', 0) == 0    # planar registration only
