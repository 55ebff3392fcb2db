"""The package as ROS users get it: package.xml, a colcon build, and the installed node.

The colcon build uses the colcon of the interpreter running the tests (the project venv) and
a copy of the work tree in a temporary workspace, so the work tree stays untouched.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
from pathlib import Path
import queue
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import threading
import time

import pytest

from startracker_align.core import kernels

REPO_ROOT = Path(__file__).resolve().parent.parent
PACKAGE = 'startracker_align'
EXECUTABLES = ('alignment_node', 'star_tracker_sim', 'bag_record', 'bag_replay')
ENTRY_POINTS = {
    'star_tracker_sim': 'startracker_align.nodes.star_tracker_sim:main',
    'alignment_node': 'startracker_align.nodes.alignment_node:main',
    'bag_record': 'startracker_align.nodes.bag_record:main',
    'bag_replay': 'startracker_align.nodes.bag_replay:main',
    'startracker-align': 'startracker_align.cli:main',
}
EXEC_DEPENDS = {'rclpy', 'geometry_msgs', 'sensor_msgs', 'std_msgs', 'diagnostic_msgs',
                'std_srvs', 'python3-numpy', 'python3-scipy', 'python3-yaml'}
READY_LINE = 'alignment_node ready'
READY_TIMEOUT_S = 20.0
EMAIL = re.compile(r'^[A-Za-z0-9._%+-]+@[A-Za-z0-9.-]+\.[A-Za-z]{2,}$')
#: Not copied into the temporary workspace: outputs, caches and the venv.
COPY_IGNORE = shutil.ignore_patterns('.git', '.venv', 'build', 'install', 'log', 'demo_out',
                                     'bench_out', '__pycache__', '*.egg-info', '.hypothesis',
                                     '.pytest_cache', '*.so')   # colcon must build the kernels


# ------------------------------------------------------------------------ package.xml

def test_package_xml_is_valid_format_3():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO_ROOT / 'package.xml'))  # parses and validates
    assert pkg.package_format == 3
    assert pkg.name == PACKAGE
    assert pkg.licenses == ['Apache-2.0']
    assert pkg.maintainers, 'package.xml names no maintainer'
    for maintainer in pkg.maintainers:
        assert maintainer.email and EMAIL.match(maintainer.email), maintainer.email
    assert pkg.get_build_type() == 'ament_python'
    assert EXEC_DEPENDS <= {d.name for d in pkg.exec_depends}
    assert 'python3-pytest' in {d.name for d in pkg.test_depends}
    # one version everywhere
    import startracker_align
    setup_py = (REPO_ROOT / 'setup.py').read_text()
    assert f"version='{pkg.version}'" in setup_py
    assert startracker_align.__version__ == pkg.version


def test_setup_cfg_puts_scripts_where_ros2_run_looks():
    import configparser

    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(REPO_ROOT / 'setup.cfg')
    assert cfg['develop']['script_dir'] == f'$base/lib/{PACKAGE}'
    assert cfg['install']['install_scripts'] == f'$base/lib/{PACKAGE}'
    assert (REPO_ROOT / 'resource' / PACKAGE).is_file()
    assert (REPO_ROOT / 'resource' / PACKAGE).read_bytes() == b''


# ------------------------------------------------------------- the development venv

def _package_data_files(data_dir: Path) -> list[Path]:
    """The csv / yaml files under ``data_dir`` (one level of subfolders), relative paths."""
    return sorted(p.relative_to(data_dir)
                  for pattern in ('*', '*/*') for p in data_dir.glob(pattern)
                  if p.suffix in ('.csv', '.yaml') and p.is_file())


def _installed_distribution():
    try:
        return importlib.metadata.distribution(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return None


@pytest.mark.skipif(_installed_distribution() is None,
                    reason='startracker_align is not installed in this interpreter (make venv)')
def test_venv_install_has_entry_points_and_share():
    dist = _installed_distribution()
    scripts = {ep.name: ep.value for ep in dist.entry_points if ep.group == 'console_scripts'}
    assert scripts == ENTRY_POINTS
    bin_dir = Path(sysconfig.get_path('scripts'))
    for name in ENTRY_POINTS:
        assert os.access(bin_dir / name, os.X_OK), f'{bin_dir / name} missing or not executable'
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory(PACKAGE))
    assert (share / 'package.xml').read_bytes() == (REPO_ROOT / 'package.xml').read_bytes()
    for path in sorted((REPO_ROOT / 'config').glob('*.yaml')):
        assert (share / 'config' / path.name).read_bytes() == path.read_bytes()
    # package data resolves from the installed package (editable: the work tree)
    import startracker_align.core
    core_dir = Path(startracker_align.core.__file__).parent
    data_dir = REPO_ROOT / PACKAGE / 'core' / 'data'
    for path in _package_data_files(data_dir):
        assert (core_dir / 'data' / path).is_file(), path


# ------------------------------------------------------------------------ colcon build

@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory) -> Path:
    """``colcon build`` of a copy of the work tree; returns the package's install prefix."""
    colcon = Path(sysconfig.get_path('scripts')) / 'colcon'
    if not colcon.exists():
        pytest.skip(f'colcon is not installed in this interpreter ({colcon})')
    ws = tmp_path_factory.mktemp('colcon_ws')
    shutil.copytree(REPO_ROOT, ws / 'src' / PACKAGE, ignore=COPY_IGNORE, symlinks=True)
    env = dict(os.environ, COLCON_HOME=str(ws / 'colcon_home'))
    env.pop('PYTHONPATH', None)
    cmd = [str(colcon), '--log-base', str(ws / 'log'), 'build',
           '--base-paths', str(ws / 'src'),
           '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install'),
           '--event-handlers', 'console_direct+']
    proc = subprocess.run(cmd, cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}\n{proc.stderr}'
    return ws / 'install' / PACKAGE


def test_colcon_installs_executables(colcon_install):
    lib = colcon_install / 'lib' / PACKAGE
    for name in EXECUTABLES + ('startracker-align',):
        path = lib / name
        assert path.is_file(), f'{path} not installed'
        assert os.access(path, os.X_OK), f'{path} is not executable'


def test_colcon_installs_share_and_ament_index(colcon_install):
    marker = colcon_install / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    assert marker.is_file()
    share = colcon_install / 'share' / PACKAGE
    assert (share / 'package.xml').read_bytes() == (REPO_ROOT / 'package.xml').read_bytes()
    configs = sorted(p.name for p in (REPO_ROOT / 'config').glob('*.yaml'))
    assert configs, 'config/ holds no *.yaml'
    assert sorted(p.name for p in (share / 'config').glob('*.yaml')) == configs
    scenarios = sorted(p.name for p in (REPO_ROOT / 'startracker_align' / 'core' / 'data' /
                                        'scenarios').glob('*.yaml'))
    assert sorted(p.name for p in (share / 'config' / 'scenarios').glob('*.yaml')) == scenarios
    launches = sorted(p.name for p in (REPO_ROOT / 'launch').glob('*.launch.py'))
    assert sorted(p.name for p in (share / 'launch').glob('*.launch.py')) == launches


def test_colcon_installs_package_data(colcon_install):
    site = colcon_install / 'lib' / f'python{sys.version_info[0]}.{sys.version_info[1]}' / (
        'site-packages')
    data = _package_data_files(REPO_ROOT / PACKAGE / 'core' / 'data')
    assert data, 'startracker_align/core/data holds no csv/yaml'
    assert _package_data_files(site / PACKAGE / 'core' / 'data') == data
    assert not (site / 'test').exists() and not (site / 'bench').exists()


def _installed_env(install: Path, private_ros_env: dict[str, str], log_dir: Path) -> dict:
    site = install / 'lib' / f'python{sys.version_info[0]}.{sys.version_info[1]}' / (
        'site-packages')
    env = dict(private_ros_env)
    env['PYTHONPATH'] = os.pathsep.join([str(site), sysconfig.get_path('purelib')])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(install), sys.prefix])
    env['PYTHONUNBUFFERED'] = '1'
    env['ROS_LOG_DIR'] = str(log_dir)
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    return env


def test_installed_package_is_the_one_imported(colcon_install, private_ros_env, tmp_path):
    env = _installed_env(colcon_install, private_ros_env, tmp_path)
    proc = subprocess.run(
        [sys.executable, '-c', 'import startracker_align, ament_index_python.packages as a; '
         "print(startracker_align.__file__); print(a.get_package_share_directory('%s'))"
         % PACKAGE], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    module_file, share = proc.stdout.split()
    assert Path(module_file).is_relative_to(colcon_install)
    assert Path(share) == colcon_install / 'share' / PACKAGE


def test_colcon_builds_the_compiled_kernels_and_they_run(colcon_install, private_ros_env,
                                                         tmp_path):
    # the copy of the work tree holds no *.so (COPY_IGNORE): these are colcon's own build
    env = _installed_env(colcon_install, private_ros_env, tmp_path)
    env.pop('STARTRACKER_ALIGN_KERNELS', None)
    proc = subprocess.run(
        [sys.executable, '-c', 'import json; from startracker_align.core import kernels; '
         'print(json.dumps({n: [kernels.status()[n], kernels.get(n).__file__] '
         'for n in kernels.KERNEL_NAMES if kernels.get(n) is not None} | '
         '{n: [kernels.status()[n], ""] for n in kernels.KERNEL_NAMES '
         'if kernels.get(n) is None}))'],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout)
    assert set(found) == set(kernels.KERNEL_NAMES)
    for name, (state, path) in found.items():
        assert state == 'compiled', f'{name}: {state}'
        assert Path(path).is_relative_to(colcon_install), path


def test_installed_alignment_node_starts_and_stops_on_sigint(colcon_install, private_ros_env,
                                                             tmp_path):
    node = colcon_install / 'lib' / PACKAGE / 'alignment_node'
    params = colcon_install / 'share' / PACKAGE / 'config' / 'alignment.yaml'
    assert params.is_file(), f'{params} not installed'
    env = _installed_env(colcon_install, private_ros_env, tmp_path)
    proc = subprocess.Popen([str(node), '--ros-args', '--params-file', str(params)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    seen: list[str] = []
    try:
        ready = False
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not ready:
            try:
                line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            seen.append(line)
            ready = READY_LINE in line
        assert ready, (f'no {READY_LINE!r} line within {READY_TIMEOUT_S} s '
                       f'(exit code {proc.poll()}); output:\n' + ''.join(seen))
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        reader.join(timeout=10)
        while not lines.empty():
            line = lines.get()
            if line is not None:
                seen.append(line)
        assert code == 0, f'exit code {code} after SIGINT; output:\n' + ''.join(seen)
        assert sum(READY_LINE in line for line in seen) == 1, ''.join(seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
