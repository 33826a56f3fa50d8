"""The core never imports ROS (it must run where only numpy and scipy exist)."""

import subprocess
import sys

from conftest import REPO


def test_core_imports_no_ros_module():
    code = (
        'import sys\n'
        'import rangereg_ros.core as c\n'
        'import rangereg_ros.core.io, rangereg_ros.core.models, rangereg_ros.core.icp\n'
        'import pkgutil, importlib\n'
        'for m in pkgutil.iter_modules(c.__path__):\n'
        '    importlib.import_module("rangereg_ros.core." + m.name)\n'
        'bad = sorted(n for n in sys.modules if n.split(".")[0] in {"rclpy", "rosbags", '
        '"sensor_msgs", "geometry_msgs", "std_msgs", "nav_msgs", "rosidl_runtime_py"})\n'
        'print(",".join(bad))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '', f'core imported ROS modules: {out.stdout}'
