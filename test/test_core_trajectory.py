"""Trajectory files and metrics: known errors on constructed trajectories, bad files."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from rangereg_ros.core.geometry import make_transform, so3_exp
from rangereg_ros.eval.trajectory import (associate, evaluate, kitti_drift, read_kitti,
                                          read_trajectory, read_tum, Trajectory, umeyama,
                                          write_kitti, write_tum)
from rangereg_ros.core.types import FileFormatError


def straight(n=101, step=1.0, dt=0.1):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step
    return Trajectory(T, 100.0 + dt * np.arange(n))


def curvy(n=200, rng=None):
    t = np.arange(n) * 0.1
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        T[k, :3, :3] = so3_exp(np.array([0.02 * np.sin(t[k]), 0.01, 0.3 * t[k]]))
        T[k, :3, 3] = [3 * np.cos(0.3 * t[k]), 3 * np.sin(0.3 * t[k]), 0.1 * t[k]]
    return Trajectory(T, t)


def test_tum_kitti_round_trip(tmp_path):
    tr = curvy(20)
    write_tum(tmp_path / 'a.tum', tr.stamps, tr.poses)
    back = read_tum(tmp_path / 'a.tum')
    assert np.allclose(back.poses, tr.poses, atol=1e-7)
    assert np.allclose(back.stamps, tr.stamps)
    write_kitti(tmp_path / 'a.txt', tr.poses)
    k = read_kitti(tmp_path / 'a.txt')
    assert k.stamps is None and np.allclose(k.poses, tr.poses, atol=1e-7)
    assert read_trajectory(tmp_path / 'a.txt').stamps is None        # detected by columns


@pytest.mark.parametrize('text,match', [
    ('# header\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n', r':3: expected 8 numbers'),
    ('1 0 0 0 0 0 0 1\n2 0 x 0 0 0 0 1\n', r":2: 'x' is not a number"),
    ('1 0 0 0 0 0 0 0\n', r':1: zero quaternion'),
    ('# only a comment\n\n', 'no poses'),
    ('1 0 0 0 0 0 0 1\n2 nan 0 0 0 0 0 1\n', r':2: non-finite'),
])
def test_malformed_tum(tmp_path, text, match):
    p = tmp_path / 'bad.tum'
    p.write_text(text)
    with pytest.raises(FileFormatError, match=match):
        read_tum(p)


def test_malformed_kitti_and_missing(tmp_path):
    p = tmp_path / 'bad.txt'
    p.write_text('1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 2 0 0 0 0 1 0\n')
    with pytest.raises(FileFormatError, match=r':2: rotation is not orthonormal'):
        read_kitti(p)
    with pytest.raises(FileNotFoundError):
        read_tum(tmp_path / 'nope.tum')


def test_umeyama_recovers_rigid_motion(rng):
    src = rng.normal(size=(50, 3))
    T = make_transform(so3_exp(np.array([0.3, -0.2, 1.0])), np.array([1.0, 2.0, -3.0]))
    dst = src @ T[:3, :3].T + T[:3, 3]
    est, s = umeyama(src, dst)
    assert s == 1.0 and np.allclose(est, T, atol=1e-10)


def test_ate_aligned_vs_unaligned():
    gt = curvy()
    T = make_transform(so3_exp(np.array([0.0, 0.0, 0.5])), np.array([2.0, -1.0, 0.5]))
    est = Trajectory(np.einsum('ij,njk->nik', T, gt.poses), gt.stamps)
    ev = evaluate(est, gt)
    assert ev.ate_aligned['rmse'] < 1e-9
    assert ev.rpe_frame_translation['rmse'] < 1e-9 and ev.drift['translation_pct'] < 1e-6
    # A pure offset d gives an unaligned ATE of exactly |d|.
    off = gt.poses.copy()
    off[:, :3, 3] += [0.3, 0.4, 0.0]
    ev2 = evaluate(Trajectory(off, gt.stamps), gt)
    assert ev2.ate_unaligned['rmse'] == pytest.approx(0.5, abs=1e-12)
    assert ev2.ate_aligned['rmse'] < 1e-9


def test_scale_error_gives_known_drift_and_rpe():
    gt = straight(n=301, step=1.0)             # 300 m
    est = Trajectory(gt.poses.copy(), gt.stamps)
    est.poses[:, 0, 3] *= 1.02                  # 2 % too long everywhere
    ev = evaluate(est, gt)
    assert ev.drift['standard'] and ev.drift['lengths'] == [100.0, 200.0]
    assert ev.drift['translation_pct'] == pytest.approx(2.0, rel=1e-9)
    assert ev.drift['rotation_deg_per_100m'] == pytest.approx(0.0, abs=1e-9)
    assert ev.rpe_frame_translation['rmse'] == pytest.approx(0.02, rel=1e-9)
    assert ev.rpe_metre_translation_pct['mean'] == pytest.approx(2.0, rel=1e-9)


def test_yaw_bias_gives_known_rotation_drift():
    gt = straight(n=251, step=1.0)
    est = Trajectory(gt.poses.copy(), gt.stamps)
    rate = np.radians(0.01)                     # rad per metre -> 1 deg / 100 m
    for k in range(len(est)):
        est.poses[k, :3, :3] = so3_exp(np.array([0.0, 0.0, rate * k]))
    d = kitti_drift(est.poses, gt.poses)
    assert d['rotation_deg_per_100m'] == pytest.approx(1.0, rel=1e-6)


def test_short_trajectory_falls_back_and_says_so():
    gt = straight(n=41, step=0.5)               # 20 m
    est = Trajectory(gt.poses.copy(), gt.stamps)
    est.poses[:, 0, 3] *= 1.01
    d = evaluate(est, gt).drift
    assert not d['standard'] and 'shorter than the 100 m' in d['note']
    assert d['lengths'][0] == pytest.approx(2.0) and len(d['lengths']) == 8
    assert d['translation_pct'] == pytest.approx(1.0, rel=1e-6)


def test_association_by_stamp():
    gt = straight(n=50)
    est = Trajectory(gt.poses[::2].copy(), gt.stamps[::2] + 0.004)
    ie, ig = associate(est, gt)
    assert np.array_equal(ig, np.arange(0, 50, 2)) and np.array_equal(ie, np.arange(25))
    late = Trajectory(gt.poses.copy(), gt.stamps + 1000.0)
    with pytest.raises(ValueError, match='no overlapping time stamps'):
        evaluate(late, gt)
    with pytest.raises(ValueError, match='equal lengths'):
        associate(Trajectory(gt.poses[:10]), Trajectory(gt.poses))


def test_evaluate_cli(tmp_path):
    gt = curvy(60)
    est = gt.poses.copy()
    est[:, :3, 3] *= 1.01
    write_tum(tmp_path / 'gt.tum', gt.stamps, gt.poses)
    write_tum(tmp_path / 'est.tum', gt.stamps, est)
    png = tmp_path / 'p.png'
    cmd = [sys.executable, '-m', 'rangereg_ros.cli.main', 'evaluate',
           str(tmp_path / 'est.tum'), str(tmp_path / 'gt.tum'), '--json', '--plot', str(png)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d['num_matched'] == 60 and d['ate_aligned_m']['rmse'] < d['ate_unaligned_m']['rmse']
    assert png.stat().st_size > 10000
    (tmp_path / 'bad.tum').write_text('1 2 3\n')
    out = subprocess.run(cmd[:4] + [str(tmp_path / 'bad.tum'), str(tmp_path / 'gt.tum')],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and 'Traceback' not in out.stderr
    assert out.stderr.strip().count('\n') == 0 and 'bad.tum:1: expected' in out.stderr
