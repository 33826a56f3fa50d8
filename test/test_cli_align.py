"""``rangereg align``: JSON output, overrides, and one-line errors with exit status 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import assert_transform_close, DATA_DIR, pose, room_scan
from rangereg_ros.cli import CliError, parse_sets
from rangereg_ros.cli.main import main
from rangereg_ros.core import io
from rangereg_ros.core.config import load_config

OUTDOOR = DATA_DIR / 'koide3_gicp_outdoor_pair'


@pytest.fixture(scope='module')
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp('pair')
    T = pose(0.1, 0.05, 0.0, yaw=0.05)
    io.write_ply(d / 'target.ply', room_scan(np.eye(4), n_az=720, n_el=64, seed=1))
    io.write_pcd(d / 'source.pcd', room_scan(T, n_az=720, n_el=64, seed=2))
    return d, T


def run_cli(*args):
    return subprocess.run([sys.executable, '-m', 'rangereg_ros.cli.main', *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_json_output_on_the_real_outdoor_pair():
    out = run_cli('align', OUTDOOR / '251371071.pcd', OUTDOOR / '251370668.pcd', '--json')
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert {'T_target_source', 'converged', 'iterations', 'rmse', 'fitness',
            'num_correspondences', 'time_s'} <= set(res)
    assert_transform_close(np.array(res['T_target_source']),
                           np.loadtxt(OUTDOOR / 'T_target_source.txt'), 0.02, 0.3)
    assert 0 < res['time_s'] < 60 and res['num_correspondences'] > 1000


def test_set_overrides_and_init_file(pair, capsys, tmp_path):
    d, T = pair
    init = tmp_path / 'init.txt'
    np.savetxt(init, pose(0.08, 0.04, 0.0, yaw=0.04))
    rc = main(['align', str(d / 'source.pcd'), str(d / 'target.ply'), '--init', str(init),
               '--set', 'metric=point_to_point', '--set', 'solver=dual_quaternion',
               '--set', 'sampling.method=random', '--set', 'sampling.random.ratio=0.3',
               '--set', 'sampling.apply_to=source',
               '--set', 'matching.method=closest_point', '--set', 'weighting.method=huber',
               '--set', 'rejection.methods=[max_distance,trimmed]',
               '--set', 'convergence.max_iterations=80', '--json'])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert_transform_close(np.array(res['T_target_source']), T, 0.02, 0.5)


def test_target_can_be_a_primitive(tmp_path, capsys):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(2000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pts = 0.5 * v[v[:, 2] > 0.2]
    pts[:, 2] *= 1.0
    io.write_xyz(tmp_path / 'cap.xyz', pts - [0.02, 0.01, 0.0])
    rc = main(['align', str(tmp_path / 'cap.xyz'), 'sphere:radius=0.5', '--json',
               '--set', 'metric=point_to_point', '--set', 'solver=svd',
               '--set', 'sampling.method=all'])
    assert rc == 0
    T = np.array(json.loads(capsys.readouterr().out)['T_target_source'])
    # a spherical cap only fixes the translation
    assert np.allclose(T[:3, 3] + T[:3, :3] @ [-0.02, -0.01, 0.0], 0, atol=2e-3)


@pytest.mark.parametrize('args,message', [
    (['align', 'missing.ply', 'missing2.ply'], 'missing.ply'),
    (['align', '{src}', '{tgt}', '--config', 'nosuch'], "unknown preset 'nosuch'"),
    (['align', '{src}', '{tgt}', '--set', 'solver=svd'],
     'metric plane_to_plane supports solvers'),
    (['align', '{src}', '{tgt}', '--set', 'nokey'], '--set expects KEY=VALUE'),
    (['align', '{src}', '{tgt}', '--init', '{bad}'], 'bad_init.txt'),
    (['align', '{garbage}', '{tgt}'], 'garbage.pcd'),
])
def test_bad_input_exits_2_with_one_line(pair, tmp_path, args, message):
    d, _ = pair
    (tmp_path / 'bad_init.txt').write_text('1 2 3\n4 5\n')
    (tmp_path / 'garbage.pcd').write_text('not a pcd file\n')
    subs = {'{src}': d / 'source.pcd', '{tgt}': d / 'target.ply',
            '{bad}': tmp_path / 'bad_init.txt', '{garbage}': tmp_path / 'garbage.pcd'}
    out = run_cli(*[subs.get(a, a) for a in args])
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in out.stderr, out.stderr
    assert message in lines[0] and lines[0].startswith('rangereg align: error:')


def test_one_set_parser_yaml_values_as_ros_parameters():
    sets = parse_sets(['convergence.max_iterations=80', 'metric = point_to_point',
                       'rejection.methods=[max_distance, trimmed]', 'a.flag=true',
                       'sampling.random.ratio=0.3', 'empty=', 'text=[unclosed'])
    assert sets == {'convergence.max_iterations': 80, 'metric': 'point_to_point',
                    'rejection.methods': ['max_distance', 'trimmed'], 'a.flag': True,
                    'sampling.random.ratio': 0.3, 'empty': '', 'text': '[unclosed'}
    with pytest.raises(CliError, match="--set expects KEY=VALUE, got 'nokey'"):
        parse_sets(['nokey'])
    # the schema takes YAML-typed values and strings alike
    typed = load_config(None, parse_sets(['convergence.max_iterations=80',
                                          'rejection.methods=[max_distance,trimmed]']))
    strings = load_config(None, {'convergence.max_iterations': '80',
                                 'rejection.methods': '[max_distance,trimmed]'})
    assert typed.to_dict() == strings.to_dict()
    assert typed.convergence.max_iterations == 80
