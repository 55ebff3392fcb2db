"""The end-to-end demo (``python -m startracker_align.demo``) and the launch file."""

from __future__ import annotations

import ast
import json
from pathlib import Path
import py_compile
import re
import subprocess
import sys

import numpy as np
import pytest

from startracker_align.core.attitude import rotvec_error_rad
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine
from startracker_align.demo import (AttitudeTrack, config_path, node_command, plot_convergence,
                                    scenario_from_files)

REPO = Path(__file__).resolve().parent.parent
ATTITUDE_LINE = re.compile(r'^attitude of st1 at t= *[0-9.]+s: \|e\| own= *[0-9.]+″ '
                           r'fused q_nom= *[0-9.]+″ fused live= *[0-9.]+″$')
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
    assert any(ATTITUDE_LINE.match(ln) for ln in proc.stdout.splitlines()), proc.stdout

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
    # the fused attitude panel: every exposure fused, the live one far better than the
    # reference's own quaternion (~64″ rms) and than the uncalibrated fusion (~86″)
    att = summary['attitude']
    assert att['reference'] == 'st1' and att['off_grid'] == 0
    assert att['fused_received'] >= st2['exposures'] - 1
    own, nom, live = att['rms_total_arcsec'].values()
    assert live < 3.0 < 30.0 < min(own, nom)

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


def test_attitude_track_compares_with_the_simulators_truth(tmp_path: Path) -> None:
    """The monitor's fused-attitude rows, without ROS: (a) the reference's own quaternion error,
    (d) finite and large (uncalibrated), (e) the received quaternion against the truth of its
    stamp; a stamp off the exposure grid is counted, not compared."""
    cfg = AlignmentConfig.from_yaml(config_path('alignment.yaml'))
    scenario = scenario_from_files([config_path(f'{t}.yaml') for t in cfg.all_trackers])
    track = AttitudeTrack(cfg, scenario)
    engine = AlignmentEngine(cfg)
    k0 = 10**9  # stamps near the node clock, as live
    for k in range(k0, k0 + 5):
        for name in cfg.all_trackers:
            e = track.sims[name].exposure(k)
            engine.add_attitude(name, e.stamp_ns, e.attitude_xyzw)
            engine.add_stars(name, e.stamp_ns, e.stars)
        (fused,) = engine.take_fused_attitudes()
        track.add(float(k - k0), fused.stamp_ns, fused.q_ref_in_icrf_xyzw)
    track.add(5.0, fused.stamp_ns + 1, fused.q_ref_in_icrf_xyzw)
    assert track.off_grid == 1 and len(track.samples) == 5
    own, nom, live = track.errors_rad().values()
    ref = track.sims['st1']
    for i, k in enumerate(range(k0, k0 + 5)):
        exp, truth = ref.exposure_and_truth(k)
        assert track.samples[i][1] == exp.stamp_ns
        np.testing.assert_allclose(own[i], truth.attitude_error_rotvec_rad, rtol=0,
                                   atol=1e-12)
    q_last = fused.q_ref_in_icrf_xyzw
    truth_last = ref.truth(k0 + 4).attitude_xyzw
    np.testing.assert_array_equal(live[-1], rotvec_error_rad(q_last, truth_last))
    arcsec = 180 / np.pi * 3600
    assert np.all(np.linalg.norm(nom, axis=1) * arcsec > 30.0)  # q_nom: ~86″ off
    assert np.all(np.linalg.norm(live, axis=1) * arcsec < 30.0)
    summary = track.summary()
    assert summary['fused_received'] == 5 and summary['off_grid'] == 1
    assert list(summary['rms_total_arcsec']) == list(track.rows)
    png = tmp_path / 'c.png'
    plot_convergence({}, png, 1800.0, 0.1, track)
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
