"""``rangereg sweep``: pairs on Dask (embedded, a real scheduler), resume, faults, determinism."""

from __future__ import annotations

import csv
import functools
import json
import os
from pathlib import Path
import subprocess
import sys
import time

from conftest import REPO
import numpy as np
import pytest
from rangereg_ros.cli.main import main
from rangereg_ros.cli.simulate import write_sequence
from rangereg_ros.cli.sweep import parse_grid, split_values
from rangereg_ros.core.io import write_ply
from rangereg_ros.eval.trajectory import write_tum
from rangereg_ros.odometry.sweep import COLUMNS, dask_client, Pair, run_pair, run_sweep
from rangereg_ros.sim.simulate import make_sequence, SensorModel

# 8 beams every 4 degrees, 1 degree azimuth: ~2,900 points a scan, ~10 ms a scan
SPARSE = SensorModel('sparse', tuple(np.arange(-15.0, 15.1, 4.0)), 1.0, 360.0, 0.5, 100.0,
                     0.02, frame_id='velodyne')
GRID = 'rejection.methods=[max_distance],[max_distance,trimmed]'
TRIMMED = {'rejection.methods': ['max_distance', 'trimmed']}


def _rows(path):
    with open(path, newline='') as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    """Two simulated bags, a scan folder with a --gt file of its name, and a broken bag."""
    d = tmp_path_factory.mktemp('sweep_data')
    for seed in (1, 2):
        write_sequence(d / f'seq{seed}', make_sequence('indoor', SPARSE, frames=16, seed=seed))
    seq = make_sequence('indoor', SPARSE, frames=6, seed=3)
    (d / 'scans').mkdir()
    for sc in seq.scans():
        write_ply(d / 'scans' / f'{sc.index:03d}.ply', sc.points)
    _, poses = seq.ground_truth()
    (d / 'gt').mkdir()
    write_tum(d / 'gt' / 'scans.tum', np.arange(6) / 10.0, poses)   # a folder's stamps: i / 10 Hz
    (d / 'broken').mkdir()
    (d / 'broken' / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9}\n')
    return d


@pytest.fixture(scope='module')
def local_sweep(data, tmp_path_factory):
    """``rangereg sweep`` of 4 inputs (one broken) x 2 configurations on 2 local workers."""
    out = tmp_path_factory.mktemp('local') / 'out'
    argv = ['sweep', str(data / 'seq1'), str(data / 'seq2'), str(data / 'scans'),
            str(data / 'broken'), '--gt', str(data / 'gt' / 'scans.tum'), '--grid', GRID,
            '--workers', '2', '--out', str(out), '--quiet']
    r = subprocess.run([sys.executable, '-m', 'rangereg_ros.cli.main', *argv],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    return out, argv, r


def test_local_sweep_writes_rows_trajectories_report_and_leaderboard(data, local_sweep):
    out, _, r = local_sweep
    assert r.returncode == 1, r.stderr          # the broken bag's pairs failed
    assert r.stderr.strip().splitlines() == [
        f'rangereg sweep: 2 of 8 pairs failed (see {out / "results.csv"})']
    rows = _rows(out / 'results.csv')
    assert len(rows) == 8 and set(COLUMNS) <= set(rows[0])
    by = {(Path(x['input']).name, x['overrides']): x for x in rows}
    for name in ('seq1', 'seq2', 'scans'):
        for ov in ('rejection.methods=[max_distance]',
                   'rejection.methods=[max_distance, trimmed]'):
            row = by[(name, ov)]
            assert row['status'] == 'ok' and row['error'] == '' and row['config'] == \
                'lidar_odometry'
            n = 6 if name == 'scans' else 16
            assert row['scans'] == row['aligned'] == str(n)
            assert 0 < float(row['drift_percent']) < 20 and float(row['ate_m']) < 0.05
            assert float(row['ms_per_scan']) > 0
            assert row['worker'].startswith('tcp://127.0.0.1:')
            assert np.loadtxt(out / row['trajectory']).shape == (n, 8)
    assert by[('scans', 'rejection.methods=[max_distance]')]['options'] == \
        f'gt={data / "gt" / "scans.tum"}'
    for ov in ('rejection.methods=[max_distance]', 'rejection.methods=[max_distance, trimmed]'):
        bad = by[('broken', ov)]
        assert bad['status'] == 'error' and bad['trajectory'] == ''
        assert str(data / 'broken') in bad['error'] and '\n' not in bad['error']
    assert len(list((out / 'trajectories').glob('*.tum'))) == 6
    assert (out / 'report.png').stat().st_size > 10_000
    assert 'leaderboard: 2 configuration(s) x 4 input(s)' in r.stdout
    assert 'failed: broken with lidar_odometry' in r.stdout


def test_a_pair_is_the_single_odometry_run_byte_for_byte(data, local_sweep, tmp_path, capsys):
    out, _, _ = local_sweep
    rows = {(Path(x['input']).name, x['overrides']): x for x in _rows(out / 'results.csv')}
    for name, value in (('seq1', '[max_distance, trimmed]'), ('seq2', '[max_distance]')):
        single = tmp_path / f'{name}.tum'
        assert main(['odometry', str(data / name), '--set', f'rejection.methods={value}',
                     '--out', str(single), '--quiet']) == 0
        row = rows[(name, f'rejection.methods={value}')]
        assert (out / row['trajectory']).read_bytes() == single.read_bytes()


def test_resume_reuses_the_finished_rows_without_a_cluster(data, local_sweep):
    out, argv, _ = local_sweep
    before = {(x['input'], x['overrides']): x for x in _rows(out / 'results.csv')}
    good = [a for a in argv if a != str(data / 'broken')]
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, '-m', 'rangereg_ros.cli.main', *good],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    assert '6 pairs: 0 run, 6 reused, 0 failed' in r.stdout and r.stderr == ''
    assert time.monotonic() - t0 < 20             # no cluster was started
    after = {(x['input'], x['overrides']): x for x in _rows(out / 'results.csv')}
    assert len(after) == 8                        # the broken bag's rows stay in the file
    assert all(after[k] == before[k] for k in after)


@pytest.fixture(scope='module')
def client():
    with dask_client(workers=2) as c:
        yield c


def _pairs(data, overrides_list, limit=6):
    return [Pair(str(data / s), 'lidar_odometry', ov, limit=limit)
            for ov in overrides_list for s in ('seq1', 'seq2')]


def test_resume_runs_only_the_new_pairs_and_force_runs_all(data, client, tmp_path):
    first = run_sweep(_pairs(data, [{}]), tmp_path, client)
    assert (first.ran, first.reused, len(first.failed)) == (2, 0, 0)
    second = run_sweep(_pairs(data, [{}, TRIMMED]), tmp_path, client)
    assert (second.ran, second.reused) == (2, 2)
    assert [r['finished'] for r in second.rows[:2]] == [r['finished'] for r in first.rows]
    assert len(_rows(tmp_path / 'results.csv')) == 4
    forced = run_sweep(_pairs(data, [{}, TRIMMED]), tmp_path, client, force=True)
    assert (forced.ran, forced.reused) == (4, 0)
    assert len(_rows(tmp_path / 'results.csv')) == 4     # each pair run replaced its row
    # a change of options (here the scan limit) is another pair
    other = run_sweep(_pairs(data, [{}], limit=5), tmp_path, client)
    assert other.ran == 2 and {r['options'] for r in other.rows} == {'limit=5'}


def die_once(pair, marker, victim):
    """Kill this worker process the first time the victim's pair runs (a marker says so)."""
    if Path(pair.input).name == victim and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os._exit(1)
    return run_pair(pair)


def test_a_dead_worker_has_its_pair_rescheduled(data, client, tmp_path):
    marker = tmp_path / 'killed'
    task = functools.partial(die_once, marker=str(marker), victim='seq1')
    res = run_sweep(_pairs(data, [{}]), tmp_path / 'out', client, task=task)
    assert marker.is_file()                       # a worker did die running seq1's pair
    assert [r['status'] for r in res.rows] == ['ok', 'ok'] and res.ran == 2
    seq1 = res.rows[0]
    assert Path(seq1['input']).name == 'seq1' and seq1['aligned'] == '6'
    assert np.loadtxt(tmp_path / 'out' / seq1['trajectory']).shape == (6, 8)


def test_a_pair_that_raises_is_an_error_row_and_the_others_go_on(data, client, tmp_path):
    pairs = _pairs(data, [{}]) + [Pair(str(data / 'seq1'), 'lidar_odometry',
                                       {'max_range': 'far'}, limit=6)]
    res = run_sweep(pairs, tmp_path, client)
    assert [r['status'] for r in res.rows] == ['ok', 'ok', 'error']
    assert 'max_range' in res.rows[2]['error'] and '\n' not in res.rows[2]['error']


@pytest.fixture
def dask_cluster(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 (one thread each)."""
    sf = tmp_path / 'scheduler.json'
    base = [sys.executable, '-m', 'dask']
    procs = [subprocess.Popen(base + ['scheduler', '--host', '127.0.0.1', '--port', '0',
                                      '--no-dashboard', '--scheduler-file', str(sf)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sf.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        for k in range(2):
            procs.append(subprocess.Popen(
                base + ['worker', '--scheduler-file', str(sf), '--host', '127.0.0.1',
                        '--nthreads', '1', '--no-dashboard', '--name', f'w{k}'],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client
        with Client(scheduler_file=str(sf), timeout='60s') as c:
            c.wait_for_workers(2, timeout=60)
            workers = set(c.scheduler_info()['workers'])
        yield json.loads(sf.read_text())['address'], workers
    finally:
        for group in (procs[1:], procs[:1]):      # the workers, then the scheduler
            for p in group:
                p.terminate()
            for p in group:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_sweep_on_a_dask_scheduler_uses_both_workers(data, dask_cluster, tmp_path, capsys):
    address, workers = dask_cluster
    assert main(['sweep', str(data / 'seq1'), str(data / 'seq2'), '--grid', GRID,
                 '--scheduler', address, '--out', str(tmp_path), '--quiet']) == 0
    assert f'on {address}' in capsys.readouterr().out
    rows = _rows(tmp_path / 'results.csv')
    assert [r['status'] for r in rows] == ['ok'] * 4
    assert {r['worker'] for r in rows} == workers and len(workers) == 2


@pytest.mark.parametrize('args,needle', [
    (['--config', 'no_such_preset'], 'no_such_preset'),
    (['--grid', 'no_such.key=1,2'], "unknown parameter 'no_such.key'"),
    (['--grid', 'max_range=30.0,far'], 'max_range'),
    (['--grid', 'rejection.methods=[max_distance,trimmed'], 'unbalanced'),
    (['--grid', 'max_range'], 'KEY=V1,V2'),
    (['--grid', 'max_range=1.0,,2.0'], 'empty value'),
    (['--gt', 'elsewhere.tum'], 'matches no input'),
    (['--workers', '0'], '--workers must be >= 1'),
    (['--scheduler', 'tcp://127.0.0.1:1', '--workers', '2'], '--workers sizes'),
])
def test_bad_arguments_exit_2_before_any_work(data, tmp_path, capsys, args, needle):
    out = tmp_path / 'out'
    assert main(['sweep', str(data / 'seq1'), *args, '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('rangereg sweep: error:') and needle in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_grid_values_split_at_top_level_commas_and_parse_as_set():
    assert split_values('[a,b],[c],{k: 1, j: 2},"x,y"') == [
        '[a,b]', '[c]', '{k: 1, j: 2}', '"x,y"']
    assert parse_grid(['rejection.methods=[max_distance],[max_distance, trimmed]',
                       'max_range=30,50.5,true']) == [
        ('rejection.methods', [['max_distance'], ['max_distance', 'trimmed']]),
        ('max_range', [30, 50.5, True])]
