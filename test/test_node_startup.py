"""Start-up of the node processes as a user meets it: typos, ``--help``, console feedback.

Multi-process: every test starts the real executables (``startracker_align.demo.start_node``,
the console scripts ``ros2 run`` runs) on a private ROS domain and reads what they print
(rclpy's console logger writes to stderr). Waits are bounded (a failure guard, never a timing
assertion).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
import re
import subprocess
import sys
import time

import pytest

from startracker_align.cli import main as cli_main
from startracker_align.core.config import GLOBAL_PARAMETERS, TRACKER_PARAMETERS
from startracker_align.core.simulator import SIMULATOR_NODE_PARAMETERS
from startracker_align.demo import NodeProcess, node_command, start_node, stop_nodes

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'
WAIT_S = 60.0

ALIGNMENT_YAML = (CONFIG / 'alignment.yaml').read_text(encoding='utf-8')


def _params_file(tmp_path: Path, node: str, lines: list[str], base: str = '') -> Path:
    """A ROS parameter file: ``base`` (a shipped file's text) plus ``lines`` under
    ``<node>: ros__parameters:``."""
    text = base or f'{node}:\n  ros__parameters:\n'
    path = tmp_path / f'{node.strip("/*") or "all"}.yaml'
    path.write_text(text.rstrip('\n') + '\n' + ''.join(f'    {ln}\n' for ln in lines),
                    encoding='utf-8')
    return path


def _run(executable: str, args: list[str], env: dict[str, str],
         timeout_s: float = WAIT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*node_command(executable), *args], env=env, capture_output=True,
                          text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)


def _fatal_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith('[FATAL]')]


def _message(line: str) -> str:
    """The message of a console log line ``[LEVEL] [stamp] [logger]: message``."""
    return line.split(']: ', 1)[1]


# -- unknown and invalid parameters: exit 2, one FATAL line --------------------------------

@pytest.mark.parametrize('lines, fatal', [
    (['estimatr: gls', 'use_sim_time: false',
      'qos_overrides./st1/stars.subscription.depth: 10'],
     'invalid parameters: unknown parameter(s): estimatr (did you mean estimator?)'),
    (['estimatr: gls', 'st2.noise_modle: isotropic', 'colour: red'],
     'invalid parameters: unknown parameter(s): colour, estimatr (did you mean estimator?), '
     'st2.noise_modle (did you mean st2.noise_model?)'),
    (['max_stars_per_frame: 2.5'],
     'invalid parameters: max_stars_per_frame: expected an integer in [1, 10000], got 2.5'),
    (['initial_bound_arcmin: -1.0'],
     'invalid parameters: initial_bound_arcmin: expected > 0 and <= 600, got -1.0'),
    (['startup_grace_s: fast'],
     "invalid parameters: startup_grace_s: expected a number in [0, 3600], got 'fast'"),
])
def test_alignment_node_refuses_bad_parameters_with_exit_2_and_one_fatal_line(
        tmp_path: Path, private_ros_env: dict[str, str], lines: list[str], fatal: str) -> None:
    params = _params_file(tmp_path, 'alignment_node', lines, ALIGNMENT_YAML)
    done = _run('alignment_node', ['--ros-args', '--params-file', str(params)],
                private_ros_env)
    assert done.returncode == 2, done.stderr
    assert [_message(ln) for ln in _fatal_lines(done.stderr)] == [fatal], done.stderr
    assert 'Traceback' not in done.stderr and 'ready' not in done.stderr


def test_offline_process_gives_the_same_message(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    params = _params_file(tmp_path, 'alignment_node', ['estimatr: gls'], ALIGNMENT_YAML)
    bag = tmp_path / 'bag'
    bag.mkdir()
    code = cli_main(['process', '--params', str(params), '--output', str(tmp_path / 'o.json'),
                     str(bag)])
    assert code == 2
    err = capsys.readouterr().err
    assert 'unknown parameter(s): estimatr (did you mean estimator?)' in err, err


@pytest.mark.parametrize('extra, fatal', [
    (['-p', 'rate_h:=3.0'], 'invalid parameters: unknown parameter(s): rate_h (did you mean '
                            'rate_hz?)'),
    (['-p', 'max_exposure:=3'], 'invalid parameters: unknown parameter(s): max_exposure (did '
                                'you mean max_exposures?)'),
    (['-p', 'rate_hz:=-5.0'], 'invalid parameters: tracker parameter `rate_hz` (tracker st1): '
                              'expected > 0 and <= 1000, got -5.0'),
    # a file of its own: rcl keeps a file's value when -p gives another type
    (['stars_per_frame: many'], 'invalid parameters: tracker parameter `stars_per_frame` '
                                "(tracker st1): expected an integer in [1, 1000], got 'many'"),
])
def test_star_tracker_sim_refuses_bad_parameters_with_exit_2_and_one_fatal_line(
        tmp_path: Path, private_ros_env: dict[str, str], extra: list[str], fatal: str) -> None:
    if extra[0] == '-p':
        args = ['--params-file', str(CONFIG / 'st1.yaml'), *extra]
    else:
        args = ['--params-file', str(_params_file(tmp_path, '/**', ['tracker_name: st1',
                                                                    *extra]))]
    done = _run('star_tracker_sim', ['--ros-args', *args, '-p', 'use_sim_time:=false'],
                private_ros_env)
    assert done.returncode == 2, done.stderr
    assert [_message(ln) for ln in _fatal_lines(done.stderr)] == [fatal], done.stderr
    assert 'Traceback' not in done.stderr


# -- --help ----------------------------------------------------------------------------------

@pytest.mark.parametrize('executable, specs, prefix', [
    ('alignment_node', GLOBAL_PARAMETERS, ''),
    ('alignment_node', TRACKER_PARAMETERS, '<name>.'),
    ('star_tracker_sim', SIMULATOR_NODE_PARAMETERS, ''),
])
def test_help_prints_the_parameter_table_without_starting_ros(
        private_ros_env: dict[str, str], executable: str, specs: tuple, prefix: str) -> None:
    # an invalid domain id makes rclpy.init fail: --help must not get that far
    env = private_ros_env | {'ROS_DOMAIN_ID': 'not-a-number'}
    done = _run(executable, ['--help'], env)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ''
    rows = {ln.split()[0]: ln for ln in done.stdout.splitlines()[1:] if ln.startswith('  ')}
    for spec in specs:
        row = rows[prefix + spec.name]
        assert f'  {spec.unit or "-"}  ' in row, row
        assert spec.constraints_text() in row, row
    assert done.stdout.startswith(f'usage: ros2 run startracker_align {executable}')


def test_help_reference_rows(private_ros_env: dict[str, str]) -> None:
    out = _run('alignment_node', ['--help'], private_ros_env).stdout
    row = next(ln for ln in out.splitlines() if ln.split()[:1] == ['summary_period_s'])
    assert row.split()[1:5] == ['s', '10', '[0,', '3600]']
    out = _run('star_tracker_sim', ['-h'], private_ros_env).stdout
    row = next(ln for ln in out.splitlines() if ln.split()[:1] == ['rate_hz'])
    assert row.split()[1:5] == ['Hz', '10', '(0,', '1000]']


# -- console feedback ------------------------------------------------------------------------

class Rig:
    """Node processes with their logs (stdout + stderr)."""

    def __init__(self, tmp_path: Path, env: dict[str, str]) -> None:
        self.tmp_path, self.env = tmp_path, env
        self.nodes: dict[str, NodeProcess] = {}

    def start(self, label: str, executable: str, args: list[str]) -> None:
        self.nodes[label] = start_node(label, executable, args, self.env,
                                       self.tmp_path / 'logs')

    def log(self, label: str) -> str:
        return self.nodes[label].log_text()

    def wait_for(self, label: str, condition: Callable[[str], bool], what: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not condition(self.log(label)):
            if self.nodes[label].process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f'gave up waiting for {what}:\n{self.log(label)[-3000:]}')
            time.sleep(0.1)

    def stop(self) -> dict[str, int]:
        return stop_nodes(list(self.nodes.values()))


@pytest.fixture
def rig(tmp_path: Path, private_ros_env: dict[str, str]) -> Iterator[Rig]:
    r = Rig(tmp_path, private_ros_env)
    try:
        yield r
    finally:
        r.stop()


def _lines(log: str, level: str) -> list[str]:
    return [_message(ln) for ln in log.splitlines() if ln.startswith(f'[{level}]')]


def test_no_tracker_heard_warns_once_each_after_the_startup_grace(rig: Rig) -> None:
    rig.start('align', 'alignment_node',
              ['--params-file', str(CONFIG / 'alignment.yaml'), '-p', 'startup_grace_s:=1.0',
               '-p', 'tracker_timeout_s:=0.2', '-p', 'diagnostics_period_s:=0.2'])
    rig.wait_for('align', lambda log: len(_lines(log, 'WARN')) >= 2, 'two WARN lines')
    time.sleep(1.0)  # more diagnostics periods: no repetition
    assert rig.stop()['align'] == 0
    log = rig.log('align')
    infos = _lines(log, 'INFO')
    assert 'waiting for st1, st2' in infos
    # which implementation runs is said once, before ready: every kernel compiled here
    assert ('kernels: pairs_c compiled, polytope_c compiled, mvee_c compiled, '
            'attitude_c compiled, exposure_c compiled, wire_c compiled') in infos
    assert log.index('kernels: ') < log.index('alignment_node ready')
    warns = _lines(log, 'WARN')
    assert len(warns) == 2, warns
    assert warns[0].startswith('st1 silent: no message yet, ') and \
        'after start-up (startup_grace_s 1)' in warns[0] and 'no pair can update' in warns[0]
    assert warns[1].startswith('st2 silent: no message yet, ')
    # the waiting line comes first, the warnings only after it
    assert log.index('waiting for st1, st2') < log.index('st1 silent')


def test_trackers_heard_then_periodic_summaries_and_no_warning(rig: Rig) -> None:
    for t in ('st1', 'st2'):
        rig.start(f'{t}_sim', 'star_tracker_sim',
                  ['-r', f'__node:={t}_sim', '--params-file', str(CONFIG / f'{t}.yaml')])
    rig.start('align', 'alignment_node',
              ['--params-file', str(CONFIG / 'alignment.yaml'), '-p', 'summary_period_s:=0.5',
               '-p', 'startup_grace_s:=60.0', '-p', 'tracker_timeout_s:=30.0'])
    summary = re.compile(
        r'^st1-st2: (?P<frames>\d+) exposures, star pairs used (?P<used>\d+) rejected '
        r'(?P<rejected>\d+), theta = \[(?P<theta>[-0-9., ]+)\] arcsec, largest semi-axis '
        r'(?P<axis>[0-9.]+) arcsec, (?P<consistent>consistent|INCONSISTENT .*)$')

    def summaries(log: str) -> list[re.Match[str]]:
        return [m for m in (summary.match(s) for s in _lines(log, 'INFO')) if m]

    rig.wait_for('align', lambda log: any(int(m['frames']) >= 5 for m in summaries(log)),
                 'a summary after five exposures')
    codes = rig.stop()
    assert codes == {'st1_sim': 0, 'st2_sim': 0, 'align': 0}, codes
    log = rig.log('align')
    infos = _lines(log, 'INFO')
    assert infos.index('waiting for st1, st2') < min(
        i for i, s in enumerate(infos) if s.startswith(('st1 heard', 'st2 heard')))
    heard = [s for s in infos if ' heard' in s]
    assert len(heard) == 2 and heard[1].endswith(': all trackers heard'), heard
    assert _lines(log, 'WARN') == [] and _lines(log, 'ERROR') == []
    last = summaries(log)[-1]
    assert int(last['used']) > 0 and len(last['theta'].split(',')) == 3
    assert float(last['axis']) > 0.0
    # counts only grow from one summary to the next
    frames = [int(m['frames']) for m in summaries(log)]
    assert frames == sorted(frames)
    assert 'publisher\'s context is invalid' not in log and 'Traceback' not in log


def test_summary_period_zero_turns_the_summary_off(rig: Rig) -> None:
    rig.start('align', 'alignment_node',
              ['--params-file', str(CONFIG / 'alignment.yaml'), '-p', 'summary_period_s:=0.0',
               '-p', 'diagnostics_period_s:=0.1'])
    rig.wait_for('align', lambda log: 'waiting for st1, st2' in log, 'the waiting line')
    time.sleep(1.0)
    assert rig.stop()['align'] == 0
    assert not any(s.startswith('st1-st2: ') for s in _lines(rig.log('align'), 'INFO'))


if __name__ == '__main__':  # pragma: no cover
    sys.exit(pytest.main([__file__, '-q']))
