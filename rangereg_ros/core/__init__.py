"""
The registration core: numpy and scipy only, never ROS.

Stages (Rusinkiewicz and Levoy 2001), one module each with a registry of named variants:
:mod:`.sampling` (SAMPLERS), :mod:`.matching` (MATCHERS), :mod:`.weighting` (WEIGHTERS),
:mod:`.rejection` (REJECTORS), :mod:`.metrics` (METRICS), :mod:`.solvers` (SOLVERS);
:mod:`.icp` runs them; :mod:`.config` is the one schema for Python, YAML and ROS.
"""

from .config import default_config, load_config, preset_names, RegistrationConfig
from .icp import Registration, register, RegistrationResult
from .types import ConfigError, FileFormatError, RegistrationError

__all__ = ['ConfigError', 'FileFormatError', 'Registration', 'RegistrationConfig',
           'RegistrationError', 'RegistrationResult', 'default_config', 'load_config',
           'preset_names', 'register']
