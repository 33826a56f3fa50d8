"""``rangereg odometry`` over a simulated bag and a scan folder, with the kiss-icp cross-check."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from rangereg_ros.cli.main import main
from rangereg_ros.cli.simulate import write_sequence
from rangereg_ros.core.io import write_ply
from rangereg_ros.sim.simulate import make_sequence
from rangereg_ros.eval.trajectory import evaluate, read_trajectory, read_tum


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp('sim')
    seq = make_sequence('indoor', 'vlp16', frames=8, seed=1)
    write_sequence(d / 'bag', seq, storage='mcap')
    return d / 'bag', seq


def test_odometry_bag_with_crosscheck(sim_bag, tmp_path, capsys):
    bag, seq = sim_bag
    out = tmp_path / 'est.tum'
    assert main(['odometry', str(bag), '--out', str(out), '--crosscheck', '--quiet',
                 '--set', 'max_range=30.0']) == 0
    text = capsys.readouterr().out
    assert '8 of 8 scans aligned' in text and 'ours vs ground truth' in text
    est = read_tum(out)
    gt = read_tum(bag / 'ground_truth.tum')
    ev = evaluate(est, gt)
    assert ev.num_matched == 8 and ev.ate_unaligned['rmse'] < 0.05
    kiss = read_tum(tmp_path / 'est.kiss_icp.tum')
    assert len(kiss) == 8 and evaluate(kiss, gt).ate_unaligned['rmse'] < 0.2
    dev = np.loadtxt(tmp_path / 'est.deviation.csv', delimiter=',', skiprows=1)
    assert dev.shape == (8, 3)
    assert np.allclose(dev[:, 1], np.linalg.norm(est.positions - kiss.positions, axis=1),
                       atol=1e-5)


def test_odometry_folder_skips_a_bad_scan(sim_bag, tmp_path, capsys):
    _, seq = sim_bag
    folder = tmp_path / 'scans'
    folder.mkdir()
    for sc in list(seq.scans())[:4]:
        write_ply(folder / f'{sc.index:03d}.ply', sc.points)
    (folder / '002b.ply').write_text('ply\nthis is not a ply file\n')
    out = tmp_path / 'f.kitti'
    assert main(['odometry', str(folder), '--out', str(out), '--format', 'kitti', '--quiet',
                 '--set', 'max_range=30.0']) == 0
    cap = capsys.readouterr()
    assert '002b.ply' in cap.err and 'skipped' in cap.err
    assert '4 of 5 scans aligned (1 skipped)' in cap.out
    est = read_trajectory(out)
    _, gt = seq.ground_truth()
    assert len(est) == 4
    assert np.linalg.norm(est.poses[-1, :3, 3] - gt[3, :3, 3]) < 0.05


@pytest.mark.parametrize('binary', [True, False])
def test_odometry_folder_ignores_the_metadata_beside_the_scans(sim_bag, tmp_path, capsys,
                                                               binary):
    _, seq = sim_bag
    folder = tmp_path / 'scans'
    folder.mkdir()
    stamps, gt = seq.ground_truth()
    for sc in list(seq.scans())[:4]:
        if binary:
            write_ply(folder / f'{sc.index:03d}.ply', sc.points)
        else:
            np.savetxt(folder / f'{sc.index:03d}.txt', sc.points)
    # numeric files that would read as clouds of 3+ columns: KITTI poses, times, calibration
    np.savetxt(folder / 'poses.txt', gt[:4, :3].reshape(4, 12))
    np.savetxt(folder / 'times.txt', np.c_[stamps[:4], stamps[:4], stamps[:4]])
    (folder / 'calib.txt').write_text('P0: 1 0 0 0 0 1 0 0 0 0 1 0\n')
    out = tmp_path / 'f.kitti'
    assert main(['odometry', str(folder), '--out', str(out), '--format', 'kitti', '--quiet',
                 '--set', 'max_range=30.0']) == 0
    cap = capsys.readouterr()
    assert '4 of 4 scans aligned' in cap.out and 'skipped' not in cap.err
    est = read_trajectory(out)
    assert len(est) == 4
    assert np.linalg.norm(est.poses[-1, :3, 3] - gt[3, :3, 3]) < 0.05


@pytest.mark.parametrize('args,needle', [
    (['nope_dir'], 'nope_dir'),
    (['BAG', '--topic', '/missing'], 'no topic /missing'),
    (['BAG', '--topic', '/ground_truth'], 'not supported'),
    (['BAG', '--set', 'metric=banana'], 'banana'),
    (['BAG', '--set', 'no_such.key=1'], "unknown parameter 'no_such.key'"),
    (['BAG', '--config', 'no_such_preset'], 'no_such_preset'),
])
def test_odometry_bad_input_one_line(sim_bag, tmp_path, args, needle):
    bag, _ = sim_bag
    args = [str(bag) if a == 'BAG' else a for a in args]
    r = subprocess.run([sys.executable, '-m', 'rangereg_ros.cli.main', 'odometry', *args,
                        '--out', str(tmp_path / 'x.tum'), '--quiet'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert 'Traceback' not in r.stderr and needle in r.stderr
    assert r.stderr.startswith('rangereg odometry: error:')
