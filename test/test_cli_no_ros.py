"""The offline subcommands run where neither rclpy nor any ROS message package imports."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import assert_transform_close, DATA_DIR, REPO
import numpy as np
import pytest

BLOCKED = ('rclpy', 'sensor_msgs', 'geometry_msgs', 'nav_msgs', 'std_msgs', 'std_srvs',
           'diagnostic_msgs', 'visualization_msgs', 'builtin_interfaces', 'rcl_interfaces',
           'rosgraph_msgs')
OUTDOOR = DATA_DIR / 'koide3_gicp_outdoor_pair'
CPD = DATA_DIR / 'cpd_nonrigid_probreg'

# Runs each command through rangereg_ros.cli.main.main with every ROS package unimportable
# and prints {label: {rc, out, err, attempted}} as JSON.
RUNNER = r'''
import contextlib, importlib.abc, io, json, sys, traceback
blocked = set(sys.argv[1].split(','))
attempted = []


class NoRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in blocked:
            attempted.append(name)
            raise ImportError(f'{name} is blocked: no ROS here')
        return None


for name in [n for n in sys.modules if n.split('.')[0] in blocked]:
    del sys.modules[name]
sys.meta_path.insert(0, NoRos())
results = {}
try:
    from rangereg_ros.cli.main import main
except ImportError:
    main = None
    results['_import'] = traceback.format_exc()
for label, argv in json.loads(sys.argv[2]):
    out, err = io.StringIO(), io.StringIO()
    del attempted[:]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv) if main is not None else 'rangereg_ros.cli.main not importable'
        except BaseException:
            rc = 'raised'
            traceback.print_exc()
    results[label] = {'rc': rc, 'out': out.getvalue(), 'err': err.getvalue(),
                      'attempted': sorted(set(attempted))}
results['_loaded'] = sorted(n for n in sys.modules if n.split('.')[0] in blocked)
print(json.dumps(results))
'''


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp('no_ros')
    # a ground truth and an estimate 0.1 m off in x, for evaluate
    t = np.arange(20) * 0.1
    gt = np.column_stack([t, t, 0.5 * np.sin(t), np.zeros(20), np.zeros((20, 3)), np.ones(20)])
    est = gt.copy()
    est[:, 1] += 0.1
    np.savetxt(d / 'gt.tum', gt)
    np.savetxt(d / 'est.tum', est)
    # every 10th row of the real bunny pair (row i <-> row i), for motion
    np.savetxt(d / 'before.txt', np.loadtxt(CPD / 'bunny-x.txt')[::10])
    np.savetxt(d / 'after.txt', np.loadtxt(CPD / 'bunny-y.txt')[::10])
    commands = [
        ('simulate', ['simulate', str(d / 'bag'), '--scene', 'indoor', '--sensor', 'vlp16',
                      '--frames', '4', '--seed', '1', '--quiet']),
        ('odometry', ['odometry', str(d / 'bag'), '--out', str(d / 'odometry.tum'), '--quiet',
                      '--set', 'max_range=30.0']),
        ('evaluate', ['evaluate', str(d / 'est.tum'), str(d / 'gt.tum'), '--json']),
        ('align', ['align', str(OUTDOOR / '251371071.pcd'), str(OUTDOOR / '251370668.pcd'),
                   '--json']),
        ('motion', ['motion', str(d / 'before.txt'), str(d / 'after.txt'), '--set',
                    'iterations=10', '--set', 'motion.max_centres=40', '--correspondence',
                    'rows', '--out', str(d / 'field.npz'), '--json', '--quiet']),
        ('play', ['play', str(d / 'bag'), '--quiet', '--wait-for-subscribers', '0']),
    ]
    proc = subprocess.run([sys.executable, '-c', RUNNER, ','.join(BLOCKED), json.dumps(commands)],
                          capture_output=True, text=True, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return d, json.loads(proc.stdout.strip().splitlines()[-1])


def _ok(results, label):
    r = results[label]
    assert r['rc'] == 0, (f'rangereg {label} without ROS: exit {r["rc"]}, tried to import '
                          f'{r["attempted"]}\n{r["err"][-3000:]}')
    return r


def test_nothing_of_ros_was_loaded(runs):
    _, results = runs
    assert '_import' not in results, results['_import']
    assert results['_loaded'] == []
    # the block is real: play needs rclpy, and says so in one line
    play = results['play']
    assert play['rc'] == 2 and 'rclpy' in play['attempted'], play
    assert play['err'].startswith('rangereg play: error: play needs ROS 2')
    assert len(play['err'].strip().splitlines()) == 1


def test_simulate_writes_a_bag_without_ros(runs):
    d, results = runs
    r = _ok(results, 'simulate')
    assert 'wrote' in r['out'] and (d / 'bag' / 'metadata.yaml').is_file()
    assert np.loadtxt(d / 'bag' / 'ground_truth.tum').shape == (4, 8)


def test_odometry_over_the_simulated_bag_without_ros(runs):
    d, results = runs
    _ok(results, 'simulate')
    r = _ok(results, 'odometry')
    assert '4 of 4 scans aligned' in r['out']
    est = np.loadtxt(d / 'odometry.tum')
    gt = np.loadtxt(d / 'bag' / 'ground_truth.tum')
    assert est.shape == (4, 8) and np.allclose(est[:, 0], gt[:, 0])
    assert np.abs(est[:, 1:4] - gt[:, 1:4]).max() < 0.05


def test_evaluate_without_ros(runs):
    _, results = runs
    ev = json.loads(_ok(results, 'evaluate')['out'])
    assert ev['num_matched'] == 20
    assert ev['ate_unaligned_m']['rmse'] == pytest.approx(0.1, abs=1e-6)
    assert ev['ate_aligned_m']['rmse'] < 1e-6


def test_align_the_real_outdoor_pair_without_ros(runs):
    _, results = runs
    res = json.loads(_ok(results, 'align')['out'])
    assert_transform_close(np.array(res['T_target_source']),
                           np.loadtxt(OUTDOOR / 'T_target_source.txt'), 0.02, 0.3)


def test_motion_on_the_real_bunny_pair_without_ros(runs):
    d, results = runs
    s = json.loads(_ok(results, 'motion')['out'])
    assert s['points'] == 818 and s['iterations'] == 10 and s['centres'] > 0
    assert s['correspondence']['pairs'] == 818 and s['mean_displacement'] > 0.05
    field = np.load(d / 'field.npz')
    assert field['displacement'].shape == (818, 3)
    assert np.allclose(field['points'], np.loadtxt(d / 'before.txt'))
