"""The node's diagnostics policy as a pure function (no ROS): levels, messages, values."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from rangereg_ros.odometry.diagnostics import (degeneracy_reason, diagnose, Diagnosis,
                                               direction_name, due, ERROR, OK, Thresholds,
                                               WARN)

TH = Thresholds(warn_rmse=0.2, error_rmse=1.0, warn_fitness=0.5, error_fitness=0.2,
                crosscheck=0.5)


def result(rmse=0.05, fitness=0.9, converged=True, degenerate=False, iterations=7,
           first=False, **pipeline):
    reg = None if first else SimpleNamespace(
        rmse=rmse, fitness=fitness, iterations=iterations, converged=converged,
        num_correspondences=1234,
        degeneracy=SimpleNamespace(condition_number=42.0 if not degenerate else 9e4,
                                   degenerate=degenerate))
    return SimpleNamespace(registration=reg, timing={'register': 0.012}, **pipeline)


def test_good_alignment_is_ok_with_every_value():
    d = diagnose(result(), TH, counters={'received': 3, 'processed': 3},
                 processing_time_s=0.02, map_points=5000)
    assert isinstance(d, Diagnosis) and d.level == OK and d.message == 'ok'
    assert list(d.values)[:2] == ['received', 'processed']
    assert d.values['rmse_m'] == 0.05 and d.values['fitness'] == 0.9
    assert d.values['correspondences'] == 1234 and d.values['map_points'] == 5000
    assert d.values['processing_time_ms'] == pytest.approx(20.0)
    assert d.values['register_time_ms'] == pytest.approx(12.0)
    assert 'crosscheck_deviation_m' not in d.values


@pytest.mark.parametrize('kw,level,needle', [
    ({'rmse': 0.3}, WARN, 'weak alignment (rmse 0.300 m, fitness 0.90)'),
    ({'fitness': 0.4}, WARN, 'weak alignment'),
    ({'rmse': 1.5}, ERROR, 'poor alignment (rmse 1.500 m'),
    ({'fitness': 0.1}, ERROR, 'poor alignment'),
    ({'converged': False, 'iterations': 30}, WARN, 'not converged in 30 iterations'),
    ({'degenerate': True}, WARN, 'degenerate geometry (condition number 9e+04)'),
])
def test_thresholds_set_the_level(kw, level, needle):
    d = diagnose(result(**kw), TH)
    assert d.level == level and needle in d.message


def test_reasons_accumulate_and_the_worst_level_wins():
    d = diagnose(result(rmse=1.5, converged=False, degenerate=True), TH,
                 crosscheck_deviation=0.8)
    assert d.level == ERROR
    assert d.message.split('; ')[0].startswith('poor alignment')
    assert len(d.message.split('; ')) == 4
    assert d.message.endswith('kiss-icp disagrees by 0.800 m')


def test_first_scan_failure_and_crosscheck():
    first = diagnose(result(first=True), TH, counters={'received': 1})
    assert first.level == OK and first.message == 'first scan: tracking started'
    assert first.values == {'received': 1}
    failed = diagnose(None, TH, last_error='alignment failed at 3.000 s: too few points')
    assert failed.level == ERROR and failed.message.startswith('alignment failed')
    assert diagnose(None, TH).message == 'no scan aligned'
    near = diagnose(result(), TH, crosscheck_deviation=0.1)
    assert near.level == OK and near.values['crosscheck_deviation_m'] == 0.1
    far = diagnose(result(), TH, crosscheck_deviation=0.6)
    assert far.level == WARN and 'kiss-icp disagrees by 0.600 m' in far.message


def test_thresholds_from_node_parameters():
    params = {'diagnostics.warn_rmse': 0.1, 'diagnostics.error_rmse': 0.4,
              'diagnostics.warn_fitness': 0.7, 'diagnostics.error_fitness': 0.3,
              'crosscheck.threshold': 2.0, 'other': 'ignored'}
    th = Thresholds.from_params(params)
    assert th == Thresholds(0.1, 0.4, 0.7, 0.3, 2.0)
    assert diagnose(result(rmse=0.15), th).level == WARN
    assert diagnose(result(rmse=0.15), TH).level == OK


def test_due_publishes_on_force_level_change_or_period():
    assert due(OK, OK, 2.0, 1.0)
    assert not due(OK, OK, 0.5, 1.0)
    assert due(WARN, OK, 0.0, 1.0)
    assert due(OK, OK, 0.0, 1.0, force=True)
    assert due(OK, OK, 0.0, 0.0)


def test_directions_are_named_by_axis_or_spelled_out():
    assert direction_name((0.99, 0.05, 0.0, 1.0)) == 'x'
    assert direction_name((0.0, -1.0, 0.0)) == 'y'
    assert direction_name((0.1, 0.0, 0.95)) == 'z'
    assert direction_name((0.7, 0.7, 0.14)) == '(0.70, 0.70, 0.14)'
    assert degeneracy_reason(((1.0, 0.0, 0.0, 1.0),)) == \
        'degenerate along x (corridor): pose from the motion prior'
    assert degeneracy_reason(((1.0, 0.0, 0.0, 0.4),)) == \
        'degenerate along x (corridor): pose 40 % from the motion prior'
    assert degeneracy_reason(((1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 1.0))) == \
        'degenerate along x, y (open space): pose from the motion prior'


def test_the_pipelines_degeneracy_warns_with_the_direction():
    corridor = result(degenerate=True, degenerate_directions=((0.998, 0.06, 0.0, 1.0),),
                      degeneracy_ratio=240.0)
    d = diagnose(corridor, TH)
    assert d.level == WARN
    assert d.message == 'degenerate along x (corridor): pose from the motion prior'
    assert d.values['degenerate_directions'] == 'x'
    assert d.values['degeneracy_ratio'] == 240.0
    assert d.values['degenerate'] is True and d.values['condition_number'] == 9e4
    # analysed and not degenerate: the core's flag (rotations about the map origin) stays a
    # value and does not warn
    street = diagnose(result(degenerate=True, degenerate_directions=(),
                             degeneracy_ratio=8.0), TH)
    assert street.level == OK and street.message == 'ok'
    assert street.values['degeneracy_ratio'] == 8.0
    assert street.values['degenerate_directions'] == ''
    # not analysed (degeneracy.threshold: 0): the core's flag warns as before
    off = diagnose(result(degenerate=True, degenerate_directions=(), degeneracy_ratio=0.0),
                   TH)
    assert off.level == WARN and 'degenerate geometry (condition number 9e+04)' in off.message
    assert 'degeneracy_ratio' not in off.values
    # with a worse problem, the worst level still wins and both reasons are given
    bad = diagnose(result(rmse=1.5, degenerate_directions=((0.0, 0.0, 1.0, 0.5),),
                          degeneracy_ratio=60.0), TH)
    assert bad.level == ERROR
    assert bad.message.endswith('degenerate along z (corridor): pose 50 % from the motion '
                                'prior')
