"""One schema for Python, YAML presets and (flat) ROS parameter names."""

import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import CONFIG_DIR
from rangereg_ros.core.config import (default_config, DEFAULT_PRESET, load_config,
                                      preset_names, RegistrationConfig, resolve_preset,
                                      unflatten)
from rangereg_ros.core.nonrigid import MotionConfig
from rangereg_ros.core.types import ConfigError
from rangereg_ros.odometry.config import NODE_DEFAULT_PRESET, PipelineConfig
from rangereg_ros.odometry.node_config import node_configs, ParameterSchema

REQUIRED_PRESETS = {'default', 'point_to_point', 'point_to_plane', 'generalized_icp', 'robust',
                    'planar_2d', 'besl_mckay'}


def test_required_presets_ship_and_load_strictly():
    assert REQUIRED_PRESETS <= set(preset_names())
    for name in preset_names():
        cfg = load_config(name)
        assert isinstance(cfg, RegistrationConfig)
        # the file is a ROS parameter file keyed /** (works after a __node remap)
        assert (CONFIG_DIR / f'{name}.yaml').read_text().count('/**:') == 1


def test_besl_mckay_is_the_original():
    cfg = load_config('besl_mckay')
    assert (cfg.sampling.method, cfg.matching.method, cfg.weighting.method) == (
        'all', 'closest_point', 'constant')
    assert cfg.rejection.method == () and cfg.metric == 'point_to_point'
    assert cfg.solver == 'quaternion' and cfg.convergence.relative_error_tol > 0


def test_flatten_unflatten_round_trip_and_specs_match():
    cfg = load_config('robust')
    flat = cfg.flatten()
    assert set(flat) == {s.name for s in cfg.specs()}
    again = default_config().with_overrides(flat)
    assert again.to_dict() == cfg.to_dict()
    assert RegistrationConfig.from_dict(unflatten(flat)).to_dict() == cfg.to_dict()


def test_specs_are_typed_and_documented():
    for spec in default_config().specs():
        assert spec.type in (bool, int, float, str, list), spec
        assert spec.doc, f'{spec.name} has no description'
        if spec.type is list:
            assert spec.element_type in (str, float), spec


@pytest.mark.parametrize('overrides,message', [
    ({'metric': 'point_to_plane', 'solver': 'svd'},
     'metric point_to_plane supports solvers gauss_newton, linearized, got svd'),
    ({'sampling.method': 'bogus'}, "unknown sampling method 'bogus'; known: all, uniform"),
    ({'rejection.methods': ['max_distance', 'nope']}, "unknown rejection method 'nope'"),
    ({'metric': 'l1'}, "unknown metric method 'l1'"),
    ({'sampling.voxel.voxel_size': -1.0}, 'sampling.voxel.voxel_size must be >= 0.0'),
    ({'rejection.trimmed.ratio': 1.5}, 'rejection.trimmed.ratio must be in [0.01, 1.0]'),
    ({'convergence.max_iterations': 'many'}, 'convergence.max_iterations expects an integer'),
    ({'convergence.max_iterations': 2.5}, 'convergence.max_iterations expects an integer'),
    ({'sampling.voxel.nope': 1.0}, 'unknown parameter(s) sampling.voxel.nope'),
    ({'samplin.method': 'all'}, "unknown configuration key 'samplin'"),
    ({'sampling.methods': ['all']}, 'did you mean sampling.method'),
    ({'dof': 'spherical'}, 'dof must be one of full, planar'),
    ({'weighting.huber.scale_estimate': 'iqr'}, 'must be one of fixed, mad'),
])
def test_bad_configurations_name_the_problem(overrides, message):
    with pytest.raises(ConfigError) as err:
        default_config().with_overrides(overrides)
    assert message in str(err.value)


def test_cli_style_string_values_are_typed_by_the_schema():
    cfg = default_config().with_overrides({
        'convergence.max_iterations': '12', 'rejection.methods': '[max_distance,trimmed]',
        'rejection.trimmed.ratio': '0.8', 'schedule.scales': '[2.0, 1.0]'})
    assert cfg.convergence.max_iterations == 12
    assert cfg.rejection.method == ('max_distance', 'trimmed')
    assert cfg.rejection.options['trimmed'].ratio == 0.8
    assert cfg.schedule.scales == (2.0, 1.0)


def test_yaml_file_plain_or_ros_parameters(tmp_path):
    plain = tmp_path / 'plain.yaml'
    plain.write_text('metric: point_to_point\nsolver: dual_quaternion\n')
    ros = tmp_path / 'ros.yaml'
    ros.write_text('scan_aligner:\n  ros__parameters:\n    metric: symmetric\n'
                   '    solver: linearized\n    reference: local_map\n')
    assert load_config(str(plain)).solver == 'dual_quaternion'
    assert load_config(str(ros)).metric == 'symmetric'   # ROS-only keys are ignored


def test_bad_files_and_presets(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset 'nosuch'; presets: "):
        load_config('nosuch')
    with pytest.raises(ConfigError, match='does not exist'):
        load_config(str(tmp_path / 'missing.yaml'))
    bad = tmp_path / 'bad.yaml'
    bad.write_text('metric: [unclosed\n')
    with pytest.raises(ConfigError, match='not valid YAML'):
        load_config(str(bad))


def test_registry_refuses_unknown_variant_parameters():
    from rangereg_ros.core.sampling import SAMPLERS
    with pytest.raises(ConfigError, match='sampling.random has no parameter'):
        SAMPLERS.create('random', ratio=0.5, colour='red')
    assert SAMPLERS.create('random', ratio=0.5, seed=3)(np.zeros((100, 3))).shape == (50,)


# --------------------------------------------------------------------------- every schema
_SCHEMAS = {
    'registration': (lambda v: default_config().with_overrides(v), 'convergence',
                     'convergence.max_iterations', 0, '[1, 10000]', ''),
    'pipeline': (lambda v: PipelineConfig().with_overrides(v), 'local_map',
                 'local_map.points_per_voxel', 0, '[1, 1000]', 'pipeline '),
    'motion': (lambda v: MotionConfig().with_overrides(v), 'motion', 'motion.max_centres', 1,
               '[4, 5000]', 'motion '),
}


@pytest.mark.parametrize('schema', sorted(_SCHEMAS))
def test_every_schema_refuses_unknown_keys_and_out_of_range_values_alike(schema):
    build, section, ranged, bad, bounds, title = _SCHEMAS[schema]
    with pytest.raises(ConfigError) as err:
        build({f'{section}.bogus': 1})
    known = ranged.rsplit('.', 1)[1]
    assert re.fullmatch(rf'unknown {title}parameter\(s\) {section}\.bogus; known: '
                        rf'([a-z_]+, )*{known}(, [a-z_]+)*', str(err.value)), str(err.value)
    with pytest.raises(ConfigError) as err:
        build({ranged: bad})
    assert str(err.value) == f'{ranged} must be in {bounds}, got {bad}'


@pytest.mark.parametrize('build,name,value,choices', [
    (lambda v: default_config().with_overrides(v), 'weighting.huber.scale_estimate', 'iqr',
     'fixed, mad'),
    (lambda v: PipelineConfig().with_overrides(v), 'reference', 'map',
     'previous, local_map, model'),
    (lambda v: MotionConfig().with_overrides(v), 'motion.method', 'rigid',
     'full, small_deformation'),
    (lambda v: node_configs(overrides=v), 'motion.reference', 'next', 'previous, model'),
])
def test_every_schema_names_the_valid_choices(build, name, value, choices):
    with pytest.raises(ConfigError) as err:
        build({name: value})
    assert str(err.value) == f'{name} must be one of {choices}, got {value!r}'


def test_node_parameters_are_checked_like_the_sections():
    with pytest.raises(ConfigError) as err:
        node_configs(overrides={'qos.depth': 0})
    assert str(err.value) == 'qos.depth must be in [1, 1000], got 0'
    with pytest.raises(ConfigError, match=r'crosscheck\.threshold must be >= 0\.0'):
        node_configs(overrides={'crosscheck.threshold': float('nan')})
    with pytest.raises(ConfigError, match="unknown parameter 'voxel_sz'"):
        node_configs(overrides={'voxel_sz': 1.0})


def test_nested_sections_specs_and_yaml_form():
    pipe = PipelineConfig().with_overrides({'local_map.voxel_size': 0.5, 'max_range': 50})
    by = {s.name: s for s in pipe.specs()}
    assert by['local_map.voxel_size'].default == 0.5 and by['max_range'].type is float
    assert 'local_map' not in by and by['initial_pose'].element_type is float
    assert pipe.to_dict()['local_map']['voxel_size'] == 0.5
    assert PipelineConfig.from_dict(pipe.to_dict()) == pipe
    assert set(pipe.flatten()) == set(by)
    with pytest.raises(ConfigError, match='local_map must be a mapping'):
        PipelineConfig().updated({'local_map': 3})
    with pytest.raises(ConfigError, match='pipeline: max_range .* must exceed min_range'):
        PipelineConfig().with_overrides({'min_range': 20.0, 'max_range': 10.0})


def test_one_preset_lookup_for_the_core_and_the_node(tmp_path):
    assert resolve_preset(None) == resolve_preset(DEFAULT_PRESET) == CONFIG_DIR / 'default.yaml'
    assert resolve_preset(NODE_DEFAULT_PRESET) == CONFIG_DIR / f'{NODE_DEFAULT_PRESET}.yaml'
    assert ParameterSchema(NODE_DEFAULT_PRESET).path == resolve_preset(NODE_DEFAULT_PRESET)
    assert 'fastdds_large_clouds' not in preset_names()
    assert not any(n.startswith('node_') for n in preset_names())
    for bad in ('nosuch', str(tmp_path / 'missing.yaml')):
        with pytest.raises(ConfigError) as core_err:
            load_config(bad)
        with pytest.raises(ConfigError) as node_err:
            ParameterSchema(bad)
        assert str(core_err.value) == str(node_err.value)


def test_preset_motion_values_become_the_declared_defaults(tmp_path):
    preset = tmp_path / 'p.yaml'
    preset.write_text('metric: point_to_point\nsolver: svd\nmax_range: 40.0\n'
                      'motion:\n  sigma: 0.05\n  max_points: 100\nnot_a_key: 1\n')
    schema = ParameterSchema(str(preset))
    assert schema.by_name['motion.sigma'].default == 0.05          # MotionConfig
    assert schema.by_name['motion.max_points'].default == 100      # the node's own
    assert schema.unknown_preset_keys == ['not_a_key']
    configs = schema.build(schema.defaults())
    assert configs.motion.sigma == 0.05 and configs.pipeline.max_range == 40.0
    assert configs.registration.metric == 'point_to_point'


def test_node_configuration_needs_no_ros():
    code = ('import sys\n'
            'class Block:\n'
            '    def find_spec(self, name, path=None, target=None):\n'
            '        if name.split(".")[0] in ("rclpy", "rcl_interfaces", "sensor_msgs",\n'
            '                                  "std_msgs", "geometry_msgs", "nav_msgs"):\n'
            '            raise ImportError(name)\n'
            'sys.meta_path.insert(0, Block())\n'
            'from rangereg_ros.odometry.node_config import node_configs\n'
            'print(node_configs(overrides={"max_range": 30.0}).pipeline.max_range)\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == '30.0', out.stderr
