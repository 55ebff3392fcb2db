"""The estimation core imports and works with ROS absent.

A subprocess installs a meta-path finder that makes every ROS module (rclpy, rcl*, rmw*,
rosidl*, ament_index*, builtin_interfaces, every ``*_msgs`` / ``*_srvs`` / ``*_interfaces``
package, the bag libraries) raise ImportError, then imports every module of
``startracker_align.core``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

REPO_ROOT = Path(__file__).resolve().parent.parent

CHILD = r'''
import importlib
import importlib.abc
import json
import pkgutil
import sys

PREFIXES = ('rclpy', 'rcl_', 'rcutils', 'rmw', 'rosidl', 'ament_index', 'builtin_interfaces',
            'rpyutils', 'rosbags', 'rosbag2', 'mcap_ros2', 'sensor_msgs_py', 'tf2')
SUFFIXES = ('_msgs', '_srvs', '_interfaces')


def is_ros(name):
    top = name.split('.')[0]
    return top.startswith(PREFIXES) or top.endswith(SUFFIXES)


class RosBlocker(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if is_ros(fullname):
            raise ImportError(f'{fullname} is blocked: ROS is absent in this test')
        return None


already = sorted(m for m in sys.modules if is_ros(m))
sys.meta_path.insert(0, RosBlocker())
try:
    import rclpy  # noqa: F401
    blocker_works = False
except ImportError:
    blocker_works = True
try:
    import geometry_msgs.msg  # noqa: F401
    blocker_works = False
except ImportError:
    pass

import startracker_align.core as core

imported = []
for info in pkgutil.walk_packages(core.__path__, prefix='startracker_align.core.'):
    importlib.import_module(info.name)
    imported.append(info.name)
print(json.dumps({
    'blocker_works': blocker_works,
    'already_loaded': already,
    'imported': imported,
    'ros_loaded_after': sorted(m for m in sys.modules if is_ros(m)),
    'core_file': core.__file__,
}))
'''


def test_every_core_module_imports_without_ros(tmp_path):
    env = dict(os.environ)
    env['PYTHONPATH'] = str(REPO_ROOT)
    proc = subprocess.run([sys.executable, '-c', CHILD], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report['blocker_works'], 'the import blocker did not block rclpy / geometry_msgs'
    assert report['already_loaded'] == []
    assert report['ros_loaded_after'] == []
    assert Path(report['core_file']).resolve().parent == REPO_ROOT / 'startracker_align' / 'core'
    expected = sorted(
        'startracker_align.core.' + p.stem
        for p in (REPO_ROOT / 'startracker_align' / 'core').glob('*.py') if p.stem != '__init__'
    )
    assert set(expected) <= set(report['imported'])
    assert 'startracker_align.core.rotations' in report['imported']
