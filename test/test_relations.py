"""The SLAM benchmark's relation error (Kuemmerle et al. 2009): metric, files, CLI, real logs."""

from __future__ import annotations

from pathlib import Path

from conftest import DATA_DIR
import numpy as np
import pytest
from rangereg_ros.carmen import pose2d_to_matrix, read_carmen
from rangereg_ros.cli.main import main
from rangereg_ros.core.types import FileFormatError
from rangereg_ros.eval.relations import read_relations, relation_errors, relations_of
from rangereg_ros.eval.trajectory import write_tum

RELATIONS = Path(__file__).resolve().parent / 'data' / 'slam_benchmark'
RADISH = DATA_DIR / 'radish_2d_laser'


def _walk(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.uniform(0.1, 0.3, n), rng.normal(0, 0.02, n),
                             rng.normal(0, 0.1, n)])
    xyt = np.zeros((n, 3))
    for k in range(1, n):
        c, s = np.cos(xyt[k - 1, 2]), np.sin(xyt[k - 1, 2])
        dx, dy, dt = steps[k]
        xyt[k] = xyt[k - 1] + [c * dx - s * dy, s * dx + c * dy, dt]
    return 100.0 + 0.2 * np.arange(n), pose2d_to_matrix(xyt)


def test_a_trajectory_scores_zero_against_its_own_relations():
    stamps, poses = _walk(50)
    pairs = np.column_stack([np.arange(49), np.arange(1, 50)])
    rel = relations_of(stamps, poses, pairs)
    err = relation_errors(stamps, poses, rel)
    assert err.translation.size == 49
    assert err.translation.max() < 1e-12 and err.rotation_deg.max() < 1e-5


def test_the_error_is_the_reference_inverse_times_the_estimate():
    # Kuemmerle et al. 2009, Eq. (1): delta (-) delta* = delta*^-1 delta, in the first frame
    stamps, poses = _walk(2)
    rel = relations_of(stamps, poses, [[0, 1]])
    est = poses.copy()
    est[1] = est[1] @ pose2d_to_matrix([0.03, -0.04, np.radians(2.0)])[0]   # 5 cm, 2 deg
    err = relation_errors(stamps, est, rel)
    assert err.translation[0] == pytest.approx(0.05, abs=1e-9)
    assert err.rotation_deg[0] == pytest.approx(2.0, abs=1e-6)
    moved = pose2d_to_matrix([5.0, -3.0, 1.0])[0]                    # a different odom frame
    err2 = relation_errors(stamps, np.einsum('ij,njk->nik', moved, est), rel)
    assert err2.translation[0] == pytest.approx(0.05, abs=1e-9)


def test_unmatched_stamps_and_long_spans_are_not_scored():
    stamps, poses = _walk(60)
    rel = relations_of(stamps, poses, [[0, 1], [0, 59], [10, 11], [20, 21]])
    rel.stamps[3, 1] += 0.05                     # no pose within 1 ms of this stamp
    err = relation_errors(stamps, poses, rel, max_span_s=10.0)
    assert err.found.tolist() == [True, True, True, False]
    assert err.used.tolist() == [True, False, True, False]   # [0, 59] spans 11.8 s
    assert relation_errors(stamps, poses, rel, max_span_s=None).used.sum() == 3
    # out-of-order stamps are found as well
    rev = relation_errors(stamps[::-1], poses[::-1], rel, max_span_s=None)
    assert rev.used.sum() == 3 and rev.translation.max() < 1e-12


def test_a_malformed_relations_file_names_the_line(tmp_path):
    bad = tmp_path / 'bad.relations'
    bad.write_text('# header\n1.0 2.0 0.1 0 0 0 0 0.01\n3.0 4.0 0.1 0 0 zero 0 0\n')
    with pytest.raises(FileFormatError, match=r'bad.relations:3: a relation is 8 numbers'):
        read_relations(bad)
    with pytest.raises(FileFormatError, match='no such relations file'):
        read_relations(tmp_path / 'missing.relations')
    (tmp_path / 'empty.relations').write_text('# nothing\n')
    with pytest.raises(FileFormatError, match='no relations'):
        read_relations(tmp_path / 'empty.relations')


def test_the_benchmark_files_match_their_logs():
    # every relation of both files names two FLASER scans of the shared logs by stamp
    for name, count in (('intel', 2984), ('fr079', 1685)):
        rel = read_relations(RELATIONS / f'{name}.relations.xz')
        assert len(rel) == count
        scans = read_carmen(RADISH / f'{name}.clf.bz2').scans()
        stamps = np.array([s.stamp_s for s in scans])
        wheel = pose2d_to_matrix([s.laser_pose for s in scans])
        err = relation_errors(stamps, wheel, rel, max_diff=1e-4, max_span_s=None)
        assert err.found.all()
        assert np.median(rel.span_s) < 5.0


def test_cli_evaluate_scores_a_trajectory_against_relations(tmp_path, capsys):
    stamps, poses = _walk(30)
    rel_path = tmp_path / 'walk.relations'
    rel = relations_of(stamps, poses, np.column_stack([np.arange(29), np.arange(1, 30)]))
    with open(rel_path, 'w') as fh:
        for (a, b), T in zip(rel.stamps, rel.T):
            fh.write(f'{a:.6f} {b:.6f} {T[0, 3]:.6f} {T[1, 3]:.6f} 0 0 0 '
                     f'{np.arctan2(T[1, 0], T[0, 0]):.6f}\n')
    est = poses.copy()
    est[15:] = np.einsum('ij,njk->nik', est[14] @ pose2d_to_matrix([0.1, 0, 0])[0]
                         @ np.linalg.inv(est[14]), est[15:])     # one 10 cm jump
    write_tum(tmp_path / 'est.tum', stamps, est)
    assert main(['evaluate', str(tmp_path / 'est.tum'), '--relations', str(rel_path)]) == 0
    out = capsys.readouterr().out
    assert '29 of 29 relations have both scans' in out
    assert '(29 relations)' in out and '0.003 +- 0.018 m' in out        # 0.1 m / 29
    plot = tmp_path / 'rel.png'
    assert main(['evaluate', str(tmp_path / 'est.tum'), '--relations', str(rel_path),
                 '--plot', str(plot)]) == 0
    assert plot.stat().st_size > 10_000 and 'plot written' in capsys.readouterr().out
    assert main(['evaluate', str(tmp_path / 'est.tum'), '--relations', str(rel_path),
                 '--json']) == 0
    import json
    js = json.loads(capsys.readouterr().out)
    assert js['local']['scored'] == 29 and js['local']['translation_mean_m'] == \
        pytest.approx(0.1 / 29, abs=1e-6)
    assert main(['evaluate', str(tmp_path / 'est.tum')]) == 2
    assert 'give a ground-truth trajectory GT, or --relations' in capsys.readouterr().err


def test_laser_odometry_beats_the_wheels_on_fr079s_benchmark_relations(tmp_path, capsys):
    # the measure on a real log: local relation error, translation and rotation
    out = tmp_path / 'fr079.tum'
    assert main(['odometry', str(RADISH / 'fr079.clf.bz2'), '--limit', '500', '--out',
                 str(out), '--quiet', '--relations',
                 str(RELATIONS / 'fr079.relations.xz')]) == 0
    text = capsys.readouterr().out
    assert 'relations fr079.relations.xz: 107 of 1685 have both scans; local' in text
    assert '  wheel odometry, local: 0.032 +- 0.020 m, 0.94 +- 1.46 deg (107 relations)' in text
    rel = read_relations(RELATIONS / 'fr079.relations.xz')
    from rangereg_ros.eval.trajectory import read_tum
    est = read_tum(out)
    laser = relation_errors(est.stamps, est.poses, rel)
    scans = read_carmen(RADISH / 'fr079.clf.bz2').scans()[:500]
    wheel = relation_errors([s.stamp_s for s in scans],
                            pose2d_to_matrix([s.laser_pose for s in scans]), rel)
    assert laser.translation.size == wheel.translation.size == 107
    assert laser.translation.mean() < wheel.translation.mean()
    assert laser.rotation_deg.mean() < wheel.rotation_deg.mean()
    assert laser.translation.mean() < 0.03 and laser.rotation_deg.mean() < 0.5
