"""``rangereg motion``: outputs, JSON summary, correspondence errors and user errors."""

from __future__ import annotations

import json

from conftest import DATA_DIR
import numpy as np
import pytest
from rangereg_ros.cli.main import main
from rangereg_ros.core.io import read_cloud


@pytest.fixture(scope='module')
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp('motion')
    rng = np.random.default_rng(2)
    x, y = rng.uniform(-1, 1, (2, 600))
    before = np.c_[x, y, 0.2 * np.sin(2 * x) * np.cos(2 * y)]
    after = before + np.c_[np.zeros(600), np.zeros(600),
                           0.05 * np.exp(-np.sum(before[:, :2] ** 2, axis=1) / 0.3)]
    np.savetxt(d / 'before.txt', before)
    np.savetxt(d / 'after.txt', after)
    (d / 'motion.yaml').write_text('motion:\n  max_centres: 40\n  iterations: 12\n')
    return d, before, after


def test_cli_motion_json_out_and_interpolate(pair, capsys):
    d, before, after = pair
    out = d / 'field.ply'
    rc = main(['motion', str(d / 'before.txt'), str(d / 'after.txt'), '--config',
               str(d / 'motion.yaml'), '--set', 'method=small_deformation', '--json',
               '--correspondence', 'rows', '--out', str(out), '--interpolate', '2',
               '--plot', str(d / 'field.png')])
    assert rc == 0
    cap = capsys.readouterr()
    s = json.loads(cap.out)
    assert s['points'] == 600 and s['method'] == 'small_deformation' and s['iterations'] <= 12
    assert s['correspondence']['pairs'] == 600
    # at least halves the error of "no motion" (12 iterations, 40 centres: plumbing test)
    assert s['correspondence']['mean_error'] < 0.5 * np.linalg.norm(after - before, axis=1).mean()
    assert 'iteration 1/12' in cap.err
    cloud = read_cloud(out)
    np.testing.assert_allclose(cloud.points, before, atol=1e-5)
    mid = read_cloud(d / 'field_01.ply').points
    assert (d / 'field_02.ply').is_file() and (d / 'field.png').stat().st_size > 1000
    # the first intermediate surface is a third of the way along the recovered motion
    step = np.linalg.norm(mid - before, axis=1).mean()
    assert step == pytest.approx(s['mean_displacement'] / 3, rel=0.02)


def test_cli_motion_npz_fields(pair, capsys):
    d, before, _ = pair
    out = d / 'field.npz'
    assert main(['motion', str(d / 'before.txt'), str(d / 'after.txt'), '--set',
                 'motion.max_centres=30', '--set', 'iterations=5', '--out', str(out),
                 '--quiet']) == 0
    cap = capsys.readouterr()
    assert 'displacement mean' in cap.out and cap.err == ''
    z = np.load(out)
    for k in ('points', 'displacement', 'dilation', 'divergence', 'residual', 'dx', 'magnitude'):
        assert z[k].shape[0] == 600, k
    assert json.loads(str(z['summary']))['points'] == 600


@pytest.mark.parametrize('extra, message', [
    (['--set', 'sigmaa=1'], 'unknown motion parameter'),
    (['--set', 'method=rigid'], 'motion.method must be one of'),
    (['--interpolate', '2'], '--interpolate needs --out'),
    (['--out', 'x.obj'], 'unknown extension'),
    (['--correspondence', 'nofile.txt'], 'neither "rows" nor an existing file'),
])
def test_cli_motion_user_errors(pair, capsys, extra, message):
    d, _, _ = pair
    rc = main(['motion', str(d / 'before.txt'), str(d / 'after.txt'), '--quiet'] + extra)
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('rangereg motion: error:') and message in err
    assert len(err.splitlines()) == 1


def test_cli_motion_missing_file(pair, capsys):
    d, _, _ = pair
    assert main(['motion', str(d / 'nope.txt'), str(d / 'after.txt')]) == 2
    assert 'nope.txt' in capsys.readouterr().err


def test_cli_motion_2d_curves(tmp_path, capsys):
    # the shared fish pair is N x 2 (row i <-> row i): a 2-D field in the curve's tangent /
    # normal frames. No motion errs by 0.49 and pycpd by 0.038 (bench/nonrigid.py); zero-
    # padded to a flat "surface" it used to report a 1e-17 m field and exit 0.
    fish = DATA_DIR / 'cpd_nonrigid_probreg'
    src, dst = fish / 'fish_source.txt', fish / 'fish_target.txt'
    rc = main(['motion', str(src), str(dst), '--correspondence', 'rows', '--json', '--quiet',
               '--out', str(tmp_path / 'fish.ply'), '--plot', str(tmp_path / 'fish.png')])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    none = np.linalg.norm(np.loadtxt(src) - np.loadtxt(dst), axis=1).mean()
    assert none > 0.45
    assert s['correspondence']['mean_error'] < 0.02, s['correspondence']
    assert s['mean_displacement'] > 0.4
    cloud = read_cloud(tmp_path / 'fish.ply')
    np.testing.assert_allclose(cloud.points[:, :2], np.loadtxt(src), atol=1e-5)
    assert (tmp_path / 'fish.png').stat().st_size > 1000


def test_cli_motion_refuses_mixed_dimensions(pair, capsys):
    d, _, _ = pair
    fish = DATA_DIR / 'cpd_nonrigid_probreg' / 'fish_source.txt'
    assert main(['motion', str(d / 'before.txt'), str(fish)]) == 2
    err = capsys.readouterr().err
    assert 'is 3-D' in err and 'is 2-D' in err and err.count('\n') == 1
