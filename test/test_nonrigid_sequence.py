"""Motion through a sequence: the simulated tongue-like blob, its tracks and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rangereg_ros.cli.main import main
from rangereg_ros.core.nonrigid_sequence import analyze_sequence
from rangereg_ros.sim.deforming import deform, deforming_sequence, write_sequence
from scipy.spatial import cKDTree

FAST = {'max_centres': 50, 'iterations': 16}


@pytest.fixture(scope='module')
def seq():
    return deforming_sequence(frames=12, points=400, tags=15, seed=1)


def test_nonrigid_sim_deforming_sequence(seq):
    assert len(seq.frames) == 12 and seq.tracks.shape == (12, 15, 3)
    f0 = seq.frames[0]
    spacing = cKDTree(f0).query(f0, k=2)[0][:, 1].mean()
    # tags lie on the surface of their frame; the frames are independent samplings
    for k in (0, 6, 11):
        d = cKDTree(seq.frames[k]).query(seq.tracks[k])[0]
        assert d.max() < 3 * spacing
    assert cKDTree(seq.frames[0]).query(seq.frames[1])[0].min() > 0
    # the motion is real: 12 frames move the tags by several sample spacings
    assert np.linalg.norm(seq.tracks[-1] - seq.tracks[0], axis=1).mean() > 5 * spacing
    # the midline is rolled isometrically: stretch only, no bend-induced stretch
    line = np.c_[np.linspace(-0.03, 0.03, 50), np.zeros(50), np.zeros(50)]
    for t in (0.3, 1.0):
        moved = deform(line, t)
        length = np.linalg.norm(np.diff(moved, axis=0), axis=1).sum()
        assert length == pytest.approx(0.06 * (1 + 0.25 * np.sin(np.pi * t)), rel=1e-3)
    with pytest.raises(ValueError, match='at least 2 frames'):
        deforming_sequence(frames=1)


def test_nonrigid_sequence_tracks_against_ground_truth(seq):
    r = analyze_sequence(seq.frames, FAST, ground_truth=seq.tracks)
    none = np.linalg.norm(seq.tracks - seq.tracks[0], axis=2).mean(axis=1)
    err = r.frame_errors
    assert err.shape == (12,) and err[0] == 0
    # composed pair fields follow the tags: well below no motion at every frame, and
    # under 35 % of it at the end (drift accumulates over the 11 pairs)
    assert np.all(err[1:] < 0.6 * none[1:]), (err, none)
    assert err[-1] < 0.35 * none[-1], (err[-1], none[-1])
    assert r.tracks.shape == (12, 15, 3) and r.track_dilation.shape == (11, 15)
    assert r.track_divergence.shape == (11, 15)
    np.testing.assert_allclose(r.track_dilation_total[0], 1.0)
    np.testing.assert_allclose(r.track_dilation_total[1:], np.cumprod(r.track_dilation, 0))
    # the blob stretches and then shrinks back: positive divergence first, negative last
    med = np.median(r.track_divergence, axis=1)
    assert med[:3].mean() > 0 > med[-3:].mean(), med
    s = r.summary()
    assert len(s['frame_errors']) == 12 and len(s['pairs']) == 11
    json.dumps(s)
    with pytest.raises(ValueError, match='ground-truth tracks must have shape'):
        analyze_sequence(seq.frames[:3], FAST, ground_truth=seq.tracks)
    with pytest.raises(ValueError, match='at least 2 surfaces'):
        analyze_sequence(seq.frames[:1])


def test_cli_motion_sequence_folder(tmp_path, capsys):
    sq = deforming_sequence(frames=12, points=300, tags=10, seed=2)
    write_sequence(sq, tmp_path / 'seq')
    out, png = tmp_path / 'seq.npz', tmp_path / 'seq.png'
    rc = main(['motion', str(tmp_path / 'seq'), '--tracks', str(tmp_path / 'seq' / 'tracks.txt'),
               '--set', 'max_centres=40', '--set', 'iterations=12', '--json', '--quiet',
               '--out', str(out), '--plot', str(png)])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s['frames'] == 12 and s['tracks'] == 10 and len(s['files']) == 12
    err, none = np.array(s['frame_errors']), np.array(s['frame_errors_no_motion'])
    assert err[-1] < 0.5 * none[-1], (err, none)
    z = np.load(out)
    assert z['tracks'].shape == (12, 10, 3) and z['pair10_dilation'].shape == (300,)
    assert png.stat().st_size > 5000


def test_cli_motion_sequence_errors(tmp_path, capsys):
    sq = deforming_sequence(frames=3, points=200, tags=4, seed=0)
    paths = [str(p) for p in write_sequence(sq, tmp_path)]
    cases = [
        (paths[:2] + ['--tracks', str(tmp_path / 'tracks.txt')], 'need a sequence'),
        (paths[:2] + ['--sequence', '--tracks', str(tmp_path / 'tracks.txt')],
         'expected tracks for 2 frames'),
        (paths + ['--track-points', 'nofile'], 'neither a count nor an existing file'),
        (paths + ['--out', str(tmp_path / 'x.ply')], 'a sequence is written as .npz'),
        ([str(tmp_path / 'empty')], 'give BEFORE AFTER'),
    ]
    for extra, message in cases:
        assert main(['motion', '--quiet'] + extra) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (message, err)
