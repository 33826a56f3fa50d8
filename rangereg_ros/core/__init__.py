"""
The registration core: numpy, scipy, PyYAML (presets) and plyfile (PLY files); never ROS.

Stages (Rusinkiewicz and Levoy 2001), one module each with a registry of named variants:
:mod:`.sampling` (SAMPLERS), :mod:`.matching` (MATCHERS), :mod:`.weighting` (WEIGHTERS),
:mod:`.rejection` (REJECTORS), :mod:`.metrics` (METRICS), :mod:`.solvers` (SOLVERS);
:mod:`.icp` runs them; :mod:`.config` is the one schema for Python, YAML and ROS.
Beside them: :mod:`.models` (the registration targets, one module per family), :mod:`.io`
(cloud, mesh, model and transform files), :mod:`.geometry` and :mod:`.voxel` (SE(3), local
features, the one voxel key), :mod:`.surface` and :mod:`.nonrigid` (nonrigid motion).
"""

from .config import default_config, load_config, preset_names, RegistrationConfig
from .icp import Registration, register, RegistrationResult
from .types import ConfigError, FileFormatError, RegistrationError

__all__ = ['ConfigError', 'FileFormatError', 'Registration', 'RegistrationConfig',
           'RegistrationError', 'RegistrationResult', 'default_config', 'load_config',
           'preset_names', 'register']
