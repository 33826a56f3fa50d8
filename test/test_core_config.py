"""One schema for Python, YAML presets and (flat) ROS parameter names."""

import numpy as np
import pytest

from conftest import CONFIG_DIR
from rangereg_ros.core.config import (default_config, load_config, preset_names,
                                      RegistrationConfig, unflatten)
from rangereg_ros.core.types import ConfigError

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
