"""
The layers below the ROS node import no ROS, and the core imports no other layer.

``rangereg_ros.core`` (registration), ``odometry``, ``eval``, ``sim``, ``messages`` and ``bag``
must run where the ROS client library and the message packages are missing: only
``rangereg_ros.ros`` may import them. The core is the bottom layer: it imports nothing of the
package outside ``rangereg_ros.core``.
"""

import os
import subprocess
import sys

from conftest import REPO
import pytest

# Imports every module of the given packages (recursively) and the given modules, then prints
# the loaded top-level modules and the loaded rangereg_ros modules, one line each.
_IMPORT_ALL = '''
import importlib, pkgutil, sys
for name in sys.argv[1:]:
    mod = importlib.import_module(name)
    if hasattr(mod, "__path__"):
        for info in pkgutil.walk_packages(mod.__path__, name + "."):
            importlib.import_module(info.name)
print(",".join(sorted({n.split(".")[0] for n in sys.modules})))
print(",".join(sorted(n for n in sys.modules if n.startswith("rangereg_ros."))))
'''

LOWER_LAYERS = ('rangereg_ros.core', 'rangereg_ros.odometry', 'rangereg_ros.eval',
                'rangereg_ros.sim', 'rangereg_ros.messages', 'rangereg_ros.bag')


def _is_ros(top: str) -> bool:
    """Tell whether a top-level module belongs to ROS (client libraries, messages, IDL)."""
    return (top.startswith(('rclpy', 'rcl_', 'rosidl', 'rmw', 'rpyutils', 'ament_index'))
            or top.endswith(('_msgs', '_srvs', '_interfaces', '_actions'))
            or top in {'builtin_interfaces', 'rcl_interfaces', 'unique_identifier_msgs',
                       'service_msgs', 'type_description_interfaces', 'tf2_ros'})


def _import_all(*names):
    out = subprocess.run([sys.executable, '-c', _IMPORT_ALL, *names], capture_output=True,
                         text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    tops, package = (line.split(',') for line in out.stdout.strip().splitlines())
    return set(tops), set(package)


def test_isolation_lower_layers_import_no_ros():
    tops, _ = _import_all(*LOWER_LAYERS)
    ros = sorted(t for t in tops if _is_ros(t))
    assert ros == [], f'{", ".join(LOWER_LAYERS)} imported ROS modules: {ros}'


def test_isolation_core_imports_no_other_layer_and_no_bag_library():
    tops, package = _import_all('rangereg_ros.core')
    outside = sorted(n for n in package
                     if n != 'rangereg_ros.core' and not n.startswith('rangereg_ros.core.'))
    assert outside == [], f'rangereg_ros.core imported other layers: {outside}'
    assert 'rangereg_ros.core.models.implicit' in package    # the walk reached subpackages
    bad = sorted(t for t in tops if _is_ros(t) or t == 'rosbags')
    assert bad == [], f'rangereg_ros.core imported ROS or bag modules: {bad}'


@pytest.mark.parametrize('given, expected', [
    ({}, ('', '10000')), ({'OMP_WAIT_POLICY': 'PASSIVE'}, ('PASSIVE', '')),
    ({'GOMP_SPINCOUNT': '0'}, ('', '0'))])
def test_the_package_bounds_the_openmp_threads_spin_unless_told_otherwise(given, expected):
    """Numba's OpenMP threads spin briefly after each kernel, then sleep (the __init__)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ('OMP_WAIT_POLICY', 'GOMP_SPINCOUNT')}
    env.update(given)
    out = subprocess.run([sys.executable, '-c', 'import os, rangereg_ros; print('
                          'os.environ.get("OMP_WAIT_POLICY", ""), '
                          'os.environ.get("GOMP_SPINCOUNT", ""), sep=",")'],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert tuple(out.stdout.strip().split(',')) == expected
