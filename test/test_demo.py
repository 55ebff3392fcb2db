"""The end-to-end demo (``python -m startracker_align.demo``) and the launch file."""

from __future__ import annotations

import ast
import json
from pathlib import Path
import py_compile
import re
import subprocess
import sys

import pytest

from startracker_align.demo import config_path, node_command

REPO = Path(__file__).resolve().parent.parent
STATUS_LINE = re.compile(r'^t= *[0-9.]+s st2 frame= *\d+ \|θ̂−θ_true\|= *[0-9.]+″ '
                         r'largest semi-axis= *[0-9.]+″ contained=(yes|NO)$')


@pytest.mark.ros
def test_demo_runs_and_writes_its_outputs(tmp_path: Path) -> None:
    out = tmp_path / 'demo_out'
    proc = subprocess.run(
        [sys.executable, '-m', 'startracker_align.demo', '--duration', '8', '--out', str(out)],
        capture_output=True, text=True, encoding='utf-8', timeout=180, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('t=')]
    assert lines and all(STATUS_LINE.match(ln) for ln in lines), proc.stdout

    summary = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
    assert summary['duration_s'] == 8.0 and summary['ok'] is True
    assert summary['exit_codes'] == {'st1_sim': 0, 'st2_sim': 0, 'alignment_node': 0}
    assert 101 <= summary['ros_domain_id'] <= 232
    st2 = summary['trackers']['st2']
    assert st2['reference'] == 'st1'
    assert st2['contained'] is True
    assert st2['exposures'] > 0
    assert isinstance(st2['final_error_arcsec'], float) and st2['final_error_arcsec'] >= 0.0
    # the paper scenario: the error starts at |θ_true| ≈ 113″ and drops to the ~1.1″ bias floor
    # within a few exposures; 5″ is a loose upper bound for 8 s of 10 Hz exposures
    assert st2['final_error_arcsec'] < 5.0
    assert st2['largest_semi_axis_arcsec'] > 0.0
    assert st2['true_misalignment_arcsec'] == pytest.approx([-60.0, 30.0, -90.0], abs=1e-9)

    png = (out / 'convergence.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 10_000
    assert (out / 'alignment_state.json').is_file()
    assert 'alignment_node ready' in (out / 'logs' / 'alignment_node.log').read_text()


def test_demo_rejects_a_bad_duration(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, '-m', 'startracker_align.demo', '--duration', '0',
                           '--out', str(tmp_path / 'o')],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and '--duration' in proc.stderr
    assert not (tmp_path / 'o').exists()


def test_demo_finds_its_files_and_commands() -> None:
    for name in ('st1.yaml', 'st2.yaml', 'st3.yaml', 'alignment.yaml',
                 'alignment_3trackers.yaml'):
        assert config_path(name).is_file()
    with pytest.raises(FileNotFoundError, match='no_such.yaml'):
        config_path('no_such.yaml')
    cmd = node_command('alignment_node')
    assert cmd[-1].endswith('alignment_node')
    assert cmd[0] == sys.executable or Path(cmd[0]).parent == Path(sys.executable).parent


def test_launch_file_compiles(tmp_path: Path) -> None:
    py_compile.compile(str(REPO / 'launch' / 'demo.launch.py'),
                       cfile=str(tmp_path / 'demo.launch.pyc'), doraise=True)


def _launch_nodes_from_source() -> list[dict[str, object]]:
    """The ``Node(...)`` actions of the launch file, read with ast: package, executable, name
    (constants, or the f-string's format for the simulators)."""
    tree = ast.parse((REPO / 'launch' / 'demo.launch.py').read_text(encoding='utf-8'))
    nodes = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', None) == 'Node':
            kw = {k.arg: k.value for k in call.keywords}
            nodes.append({key: ast.unparse(kw[key]) for key in ('package', 'executable', 'name')})
    return nodes


def test_launch_file_starts_the_demo_executables_from_the_package() -> None:
    """Read without `launch` (not installable here): the launch file starts the three demo
    processes, by executables that setup.py declares, with config files the package ships."""
    nodes = _launch_nodes_from_source()
    assert [n['executable'] for n in nodes] == ["'star_tracker_sim'", "'alignment_node'"]
    assert all(n['package'] == "'startracker_align'" for n in nodes)
    setup_text = (REPO / 'setup.py').read_text(encoding='utf-8')
    for exe in ('star_tracker_sim', 'alignment_node'):
        assert f"'{exe} = startracker_align.nodes.{exe}:main'" in setup_text
    source = (REPO / 'launch' / 'demo.launch.py').read_text(encoding='utf-8')
    assert "for t in ('st1', 'st2')" in source
    for name in ('st1.yaml', 'st2.yaml', 'alignment.yaml'):
        assert (REPO / 'config' / name).is_file()


def test_launch_description_loads_where_launch_is_installed() -> None:
    """On a ROS 2 Jazzy system (``launch`` and ``launch_ros`` importable, the package in the
    ament index): the description has the two arguments and three nodes. Skipped here: the
    ``launch`` packages are not on PyPI, so this environment cannot import them."""
    pytest.importorskip('launch', reason='the ROS 2 `launch` package is not installable here '
                                         '(not on PyPI); checked on a Jazzy system')
    pytest.importorskip('launch_ros', reason='launch_ros is not installable here (not on PyPI)')
    import importlib.util

    from launch.actions import DeclareLaunchArgument
    from launch_ros.actions import Node

    spec = importlib.util.spec_from_file_location('demo_launch',
                                                  REPO / 'launch' / 'demo.launch.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    description = mod.generate_launch_description()
    entities = description.entities
    args = [e for e in entities if isinstance(e, DeclareLaunchArgument)]
    nodes = [e for e in entities if isinstance(e, Node)]
    assert sorted(a.name for a in args) == ['params_file', 'state_file']
    assert len(nodes) == 3
