"""Multi-process fault cases of the hardening issue: processes killed and restarted, bad state
files on disk, lost messages.

Every test runs on its own ``ROS_DOMAIN_ID`` (fixtures ``ros_domain_id`` / ``private_ros_env``)
with local discovery, the nodes as separate processes exactly as ``ros2 run`` runs them
(:func:`startracker_align.demo.start_node`), the shipped parameter files, the simulators at
:data:`RATE_HZ`. The test process holds a collector node (every output, by publication sequence
number, and ``/diagnostics``) and, for the message-loss case, a relay. Contract properties and
the convergence tolerance are checked by :func:`test_integration.check_pair` (tolerance derived
from the scenario's bias floor and the Cramér–Rao bound of the exposures actually used).

Waits are bounded (a failure guard, never a timing assertion).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
import copy
from functools import partial
import json
from pathlib import Path
import signal
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray

from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, load_state_file
from startracker_align.core.rotations import ARCSEC_PER_RAD, quat_to_rotvec
from startracker_align.core.simulator import Scenario, TrackerSimulator, TrackerSpec
from startracker_align.demo import NodeProcess, scenario_from_files, start_node, stop_nodes
from msg_adapters import (diagnostic_array_to_dicts,
                          numpy_to_quaternion_stamped,
                          quaternion_stamped_to_numpy, star_cloud_stamp_ns,
                          stars_to_pointcloud2)
from startracker_align.nodes.alignment_node import AlignmentNode
from test_integration import CONFIG, MIN_UPDATES, RATE_HZ, PairOutputs, RunResult, check_pair

pytestmark = pytest.mark.ros

#: ``tracker_timeout_s`` of the node in these tests (the default is 2 s), s.
TIMEOUT_S = 1.0
#: ``diagnostics_period_s`` of the node in these tests, s.
DIAGNOSTICS_PERIOD_S = 0.25
#: Failure guard for one wait (start-up and discovery included), s.
WAIT_S = 40.0


def _floats(text: str) -> np.ndarray:
    """A diagnostic list value ``[a, b, ...]`` (floats in repr: bit-exact) as an array."""
    return np.array([float(x) for x in text.strip('[]').split(',')], dtype=np.float64)


class Rig:
    """The ROS graph of one test: node processes, a collector node (and helpers) in this
    process, one executor."""

    def __init__(self, tmp_path: Path, env: dict[str, str], domain_id: int,
                 cfg: AlignmentConfig) -> None:
        self.tmp_path = tmp_path
        self.env = env
        self.cfg = cfg
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('fault_test_collector', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.outputs: dict[str, PairOutputs] = {}
        self.diagnostics: list[list[dict[str, Any]]] = []
        self.running: dict[str, NodeProcess] = {}
        self.finished: list[NodeProcess] = []
        self.reset_outputs()
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        for name in cfg.trackers:
            for topic, kind, msg_type in (('relative_attitude', 'relative', QuaternionStamped),
                                          ('misalignment', 'misalignment', QuaternionStamped),
                                          ('ellipsoid', 'ellipsoid', Float64MultiArray)):
                self.node.create_subscription(msg_type, f'/alignment/{name}/{topic}',
                                              partial(self._keep, name, kind), qos)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 50)

    def _published_before_reset(self, info: dict) -> bool:
        # The source timestamp is the publisher's system clock at publication (same machine
        # as this process): a message published before reset_outputs() -- by a node stopped
        # before it, but still queued in this reader when the executor next runs -- is older.
        return int(info['source_timestamp']) < self._since_ns

    def _keep(self, name: str, kind: str, msg: Any, info: dict) -> None:
        # looked up at call time: reset_outputs() starts a new record (a restarted node
        # numbers its publications from 1 again)
        if not self._published_before_reset(info):
            getattr(self.outputs[name], kind)[info['publication_sequence_number']] = msg

    def _on_diagnostics(self, msg: DiagnosticArray, info: dict) -> None:
        if not self._published_before_reset(info):
            self.diagnostics.append(diagnostic_array_to_dicts(msg))

    def reset_outputs(self) -> None:
        """Forget every output and diagnostics array received so far, and ignore those still
        in flight that were published before now."""
        self._since_ns = time.time_ns()
        self.outputs = {n: PairOutputs() for n in self.cfg.trackers}
        self.diagnostics = []

    # -- processes -------------------------------------------------------------------------
    def start_sim(self, tracker: str, *extra: str, label: str | None = None) -> None:
        label = label or f'{tracker}_sim'
        self.running[label] = start_node(
            label, 'star_tracker_sim',
            ['-r', f'__node:={tracker}_sim', '--params-file', str(CONFIG / f'{tracker}.yaml'),
             '-p', f'rate_hz:={RATE_HZ!r}', *extra], self.env, self.tmp_path / 'logs')

    def start_alignment(self, params_file: Path, *extra: str,
                        label: str = 'alignment_node') -> None:
        self.running[label] = start_node(
            label, 'alignment_node',
            ['--params-file', str(params_file), '-p', f'tracker_timeout_s:={TIMEOUT_S!r}',
             '-p', f'diagnostics_period_s:={DIAGNOSTICS_PERIOD_S!r}', *extra],
            self.env, self.tmp_path / 'logs')

    def kill(self, label: str) -> None:
        """SIGKILL a node process: no handler runs, nothing is saved or flushed."""
        proc = self.running.pop(label)
        proc.process.send_signal(signal.SIGKILL)
        assert proc.process.wait(timeout=10) == -signal.SIGKILL
        stop_nodes([proc])  # closes its log
        self.finished.append(proc)

    def stop(self, label: str) -> int:
        """SIGINT a node process; its exit code."""
        proc = self.running.pop(label)
        self.finished.append(proc)
        return stop_nodes([proc])[label]

    def logs(self) -> str:
        return '\n'.join(f'--- {p.label}:\n{p.log_text()[-3000:]}'
                         for p in [*self.finished, *self.running.values()])

    def close(self) -> None:
        stop_nodes(list(self.running.values()))
        self.finished += self.running.values()
        self.running.clear()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    # -- waiting and reading ---------------------------------------------------------------
    def spin(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def spin_until(self, condition: Callable[[], bool], what: str,
                   timeout_s: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            dead = {label: p.process.poll() for label, p in self.running.items()
                    if p.process.poll() is not None}
            if dead or time.monotonic() > deadline:
                got = {n: len(o.complete()) for n, o in self.outputs.items()}
                raise AssertionError(f'gave up waiting for {what}; updates {got}; exited: '
                                     f'{dead}; logs:\n{self.logs()}')
            self.executor.spin_once(timeout_sec=0.05)

    def count(self, name: str) -> int:
        """Complete updates (all three outputs) received for aligned tracker ``name``."""
        return len(self.outputs[name].complete())

    def stamps(self, name: str) -> list[int]:
        """Stamps of the complete updates of ``name``, in publication order."""
        out = self.outputs[name]
        return [quaternion_stamped_to_numpy(out.misalignment[s])[0] for s in out.complete()]

    def statuses(self, name: str) -> list[dict[str, Any]]:
        """Every status of pair ``<ref>-<name>`` received, in order."""
        pair = f'{self.cfg.reference_tracker}-{name}'
        return [s for array in self.diagnostics for s in array if s['name'] == pair]

    def result(self) -> RunResult:
        return RunResult(self.outputs, self.diagnostics, {}, {}, Path())


@pytest.fixture
def make_rig(tmp_path: Path, private_ros_env: dict[str, str], ros_domain_id: int
             ) -> Iterator[Callable[[AlignmentConfig], Rig]]:
    rigs: list[Rig] = []

    def make(cfg: AlignmentConfig) -> Rig:
        rigs.append(Rig(tmp_path, private_ros_env, ros_domain_id, cfg))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


def _largest_gap_s(stamps: Sequence[int]) -> float:
    return max((b - a) * 1e-9 for a, b in zip(stamps, stamps[1:]))


# -- a tracker process killed and restarted ----------------------------------------------------

def test_tracker_killed_and_restarted(make_rig: Callable[[AlignmentConfig], Rig]) -> None:
    """Three trackers; st3's simulator is SIGKILLed mid-run and started again.

    While st3 is silent: st1-st3 reports it (WARN, ``silent``, message age above
    ``tracker_timeout_s``), st1-st2 goes on updating without a gap. After the restart: st1-st3
    updates again (new stamps on the grid), the silence and the update gap are counted and
    reported (WARN), the gap value equals the stamp gap of the published updates; both
    pairs keep every contract property and converge (:func:`check_pair`).
    """
    params = CONFIG / 'alignment_3trackers.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in cfg.all_trackers])
    rig = make_rig(cfg)
    for t in cfg.all_trackers:
        rig.start_sim(t)
    rig.start_alignment(params)
    rig.spin_until(lambda: rig.count('st2') >= 50 and rig.count('st3') >= 50,
                   'both pairs updating')

    first_after_kill = len(rig.diagnostics)
    rig.kill('st3_sim')

    def silent_report() -> dict[str, Any] | None:
        # only reports after the kill: at start-up a tracker not heard from yet is silent too
        for array in reversed(rig.diagnostics[first_after_kill:]):
            by_name = {s['name']: s for s in array}
            if by_name.get('st1-st3', {}).get('values', {}).get('silent') == 'true':
                return by_name
        return None

    rig.spin_until(lambda: silent_report() is not None, 'st3 reported silent')
    report = silent_report()
    assert report is not None
    st13, st12 = report['st1-st3'], report['st1-st2']
    assert st13['level'] == 1 and 'st3 silent' in st13['message'], st13
    assert float(st13['values']['last_message_age_s']) > TIMEOUT_S
    assert int(st13['values']['messages_received']) > 0
    assert st13['values']['reference_silent'] == 'false'
    assert st12['values']['silent'] == 'false' and st12['values']['reference_silent'] == 'false'
    assert 'silent' not in st12['message']
    n2, n3 = rig.count('st2'), rig.count('st3')
    rig.spin_until(lambda: rig.count('st2') >= n2 + 40, 'st1-st2 updates while st3 is silent')
    assert rig.count('st3') == n3, 'st1-st3 updated while its simulator was dead'

    rig.start_sim('st3', label='st3_sim_restarted')
    rig.spin_until(lambda: rig.count('st3') >= n3 + 60 and any(
        s['values']['update_gaps'] == '1' and s['values']['silent'] == 'false'
        for s in rig.statuses('st3')), 'st1-st3 to resume and report the gap')

    after = [s for s in rig.statuses('st3') if s['values']['update_gaps'] == '1']
    # the silence ends with st3's first message, the update gap with its first update: one
    # report, or two when a report falls between them
    gap_reports = [s for s in rig.statuses('st3')
                   if 'gap(s) since the last report' in s['message']]
    assert 1 <= len(gap_reports) <= 2 and all(s['level'] == 1 for s in gap_reports), after
    values = after[-1]['values']
    assert int(values['silent_gaps']) == 1
    assert float(values['last_silent_gap_s']) > TIMEOUT_S
    assert values['reference_silent_gaps'] == '0'
    stamps3 = rig.stamps('st3')
    # the node's figure is the stamp gap between the two updates around the silence
    assert float(values['last_update_gap_s']) == _largest_gap_s(stamps3)
    assert sum((b - a) * 1e-9 > TIMEOUT_S for a, b in zip(stamps3, stamps3[1:])) == 1
    # st1-st2 never paused
    assert _largest_gap_s(rig.stamps('st2')) < TIMEOUT_S
    assert all(s['values']['update_gaps'] == '0' for s in rig.statuses('st2'))

    for name in cfg.trackers:
        figures = check_pair(rig.result(), cfg, scenario, name)
        print(f'st1-{name}: {figures}')
    assert all(rig.stop(label) == 0 for label in list(rig.running))


# -- the alignment node killed and restarted from its state file ------------------------------

def test_alignment_node_killed_resumes_from_state_file(
        make_rig: Callable[[AlignmentConfig], Rig], tmp_path: Path) -> None:
    """SIGKILL the alignment node mid-run and start it again with the same ``state_file``.

    The restarted node loads exactly the state on disk (θ̂ and P compared bit for bit with
    :func:`load_state_file` of the file, through the ``state_loaded.*`` diagnostics), counts
    frames on from the saved count (never backwards: ``frames − published`` equals the saved
    frames in every report), its first update is of a later stamp than the saved one, and the
    estimate goes on converging (:func:`check_pair` on the restarted node's outputs).
    """
    params = CONFIG / 'alignment.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in cfg.all_trackers])
    state_file = tmp_path / 'state' / 'alignment.json'
    node_args = ('-p', f'state_file:={state_file}', '-p', 'state_save_period_s:=0.2')
    rig = make_rig(cfg)
    for t in cfg.all_trackers:
        rig.start_sim(t)
    rig.start_alignment(params, *node_args)

    def saved_frames() -> int:
        return int(load_state_file(state_file)['pairs']['st2']['frames']) \
            if state_file.exists() else 0

    rig.spin_until(lambda: rig.count('st2') >= 40 and saved_frames() >= 20,
                   'updates and a saved state')
    rig.kill('alignment_node')
    saved = load_state_file(state_file)
    engine = AlignmentEngine(cfg)
    engine.load_state_dict(saved)
    pair = engine.pairs['st2']
    frames = pair.frames
    assert pair.last_stamp_ns is not None and frames >= 20
    rig.spin(0.3)  # the last outputs of the killed node in flight
    rig.reset_outputs()

    rig.start_alignment(params, *node_args, label='alignment_node_restarted')
    rig.spin_until(lambda: rig.count('st2') >= MIN_UPDATES and rig.statuses('st2'),
                   'the restarted node to update and report')

    statuses = rig.statuses('st2')
    first = statuses[0]['values']
    assert first['state_at_start'] == f'loaded from {state_file}'
    assert int(first['state_loaded.frames']) == frames
    assert int(first['state_loaded.last_stamp_ns']) == pair.last_stamp_ns
    np.testing.assert_array_equal(_floats(first['state_loaded.misalignment_rotvec_rad']),
                                  pair.estimator.theta_rad)
    np.testing.assert_array_equal(_floats(first['state_loaded.ellipsoid_rad2']).reshape(3, 3),
                                  pair.estimator.shape_rad2)
    for s in statuses:
        assert int(s['values']['frames']) - int(s['values']['published']) == frames, s
    assert rig.stamps('st2')[0] > pair.last_stamp_ns
    log = rig.running['alignment_node_restarted'].log_text()
    assert f'state loaded: st1-st2 after {frames} frames' in log, log
    figures = check_pair(rig.result(), cfg, scenario, 'st2')
    print(f'after the restart: {figures}')
    assert all(rig.stop(label) == 0 for label in list(rig.running))
    assert load_state_file(state_file)['pairs']['st2']['frames'] >= frames + MIN_UPDATES


# -- bad state files on disk ------------------------------------------------------------------

def _far_state(cfg: AlignmentConfig, scenario: Scenario, offset_arcsec: Sequence[float]
               ) -> dict[str, Any]:
    """A valid state of ``cfg`` whose θ̂ was learned from st2 mounted ``offset_arcsec`` off the
    scenario's true misalignment: far from the truth the node will see."""
    far = Scenario(scenario.name, tuple(
        TrackerSpec.from_params(t.to_params() | (
            {'true_misalignment_rotvec_arcsec': [
                a + b for a, b in zip(t.to_params()['true_misalignment_rotvec_arcsec'],
                                      offset_arcsec)]}
            if t.tracker_name == 'st2' else {}))
        for t in scenario.trackers))
    engine = AlignmentEngine(cfg)
    for k in range(1, 31):
        for t in cfg.all_trackers:
            e = TrackerSimulator(far, t).exposure(k)
            engine.add_attitude(t, e.stamp_ns, e.attitude_xyzw)
            engine.add_stars(t, e.stamp_ns, e.stars)
    assert engine.pairs['st2'].frames == 30
    return engine.state_dict()


def _bad_state_files(base: dict[str, Any]) -> dict[str, tuple[bytes, str]]:
    """``{case: (file content, what the node must say about it)}``."""
    text = json.dumps(base).encode()
    corrupt = bytearray(text)
    corrupt[len(text) // 2:len(text) // 2 + 64] = bytes(range(128, 192))
    other_pair = copy.deepcopy(base)
    other_pair['pairs'] = {'st3': other_pair['pairs'].pop('st2')}
    fingerprint = other_pair['fingerprint']
    fingerprint['trackers'] = ['st3']
    fingerprint['bounds_arcsec']['st3'] = fingerprint['bounds_arcsec'].pop('st2')
    return {
        'truncated': (text[:len(text) // 2], 'corrupt JSON'),
        'corrupt': (bytes(corrupt), 'unreadable (UnicodeDecodeError)'),
        'other_pair': (json.dumps(other_pair).encode(),
                       'state was made with other trackers/estimator/pairing/bounds'),
        'other_version': (json.dumps(base | {'version': 2}).encode(),
                          'state version 2, expected 1'),
    }


def test_bad_state_files_are_reported_and_ignored(make_rig: Callable[[AlignmentConfig], Rig],
                                                  tmp_path: Path) -> None:
    """The real executable, a state file on disk: truncated, corrupt (bytes that are not
    UTF-8), from another tracker pair, from another format version.

    For each the node starts, logs a WARN naming the file and the reason, reports it in the
    diagnostics (``state_at_start`` = ``ignored (<reason>)``), starts from q_nom (no
    ``state_loaded.*``; frames counted from zero: ``frames == published``; the first published
    θ̂ far from the file's), and replaces the file with its own state on SIGINT. The
    undamaged file (the control) is accepted by the engine, so the refusal is the damage's.
    """
    params = CONFIG / 'alignment.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in cfg.all_trackers])
    base = _far_state(cfg, scenario, [540.0, -600.0, 480.0])
    control = AlignmentEngine(cfg)
    control.load_state_dict(json.loads(json.dumps(base)))
    theta_file = control.pairs['st2'].estimator.theta_rad
    theta_true = scenario.true_misalignment_rotvec_rad('st1', 'st2')
    assert np.linalg.norm(theta_file - theta_true) * ARCSEC_PER_RAD > 800.0

    rig = make_rig(cfg)
    for t in cfg.all_trackers:
        rig.start_sim(t)
    for case, (content, reason) in _bad_state_files(base).items():
        state_file = tmp_path / f'{case}.json'
        state_file.write_bytes(content)
        rig.reset_outputs()
        label = f'alignment_node_{case}'
        rig.start_alignment(params, '-p', f'state_file:={state_file}', label=label)
        rig.spin_until(lambda: rig.count('st2') >= 5 and rig.statuses('st2'),
                       f'{case}: updates and a report')
        log = rig.running[label].log_text()
        assert f'state file {state_file} ignored, starting from q_nom: ' in log, log
        assert reason in log, log
        for s in rig.statuses('st2'):
            values = s['values']
            assert values['state_at_start'].startswith('ignored (') and \
                reason in values['state_at_start'], (case, values['state_at_start'])
            assert not any(k.startswith('state_loaded.') for k in values), case
            assert values['frames'] == values['published'], (case, values)
        out = rig.outputs['st2']
        first = out.misalignment[out.complete()[0]]
        theta_first = quat_to_rotvec(quaternion_stamped_to_numpy(first)[1])
        assert np.linalg.norm(theta_first - theta_file) * ARCSEC_PER_RAD > 500.0, case
        assert rig.stop(label) == 0, rig.logs()
        replaced = AlignmentEngine(cfg)
        replaced.load_state_dict(load_state_file(state_file))
        assert replaced.pairs['st2'].frames >= 5


# -- lost messages -----------------------------------------------------------------------------

class DroppingRelay:
    """Forwards ``src`` to ``dst`` (``PointCloud2``), dropping every ``drop_every``-th message."""

    def __init__(self, node: Node, src: str, dst: str, drop_every: int) -> None:
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.drop_every = drop_every
        self.received = 0
        self.dropped_stamps_ns: list[int] = []
        self._pub = node.create_publisher(PointCloud2, dst, qos)
        node.create_subscription(PointCloud2, src, self._on_message, qos)

    def _on_message(self, msg: PointCloud2) -> None:
        self.received += 1
        if self.received % self.drop_every == 0:
            self.dropped_stamps_ns.append(star_cloud_stamp_ns(msg))
            return
        self._pub.publish(msg)


def test_ten_percent_of_star_messages_lost(make_rig: Callable[[AlignmentConfig], Rig]) -> None:
    """st2's simulator publishes its stars to ``/st2/stars_raw``; a relay in this process
    forwards them to ``/st2/stars`` dropping every 10th (deterministic 10 % loss).

    Every lost cloud leaves st2's exposure incomplete (its attitude came) and st1's of the same
    stamp unmatched: the node counts both (``drops.incomplete_exposure``,
    ``reference_drops.unmatched_exposure``) for every lost cloud between its first and last
    update; no lost stamp is ever published; the estimate still keeps every contract property and
    converges to the derived tolerance (:func:`check_pair`).
    """
    params = CONFIG / 'alignment.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in cfg.all_trackers])
    rig = make_rig(cfg)
    relay = DroppingRelay(rig.node, '/st2/stars_raw', '/st2/stars', 10)
    rig.start_sim('st1')
    rig.start_sim('st2', '-r', '/st2/stars:=/st2/stars_raw')
    rig.start_alignment(params)
    rig.spin_until(lambda: rig.count('st2') >= MIN_UPDATES, f'{MIN_UPDATES} updates')

    stamps = rig.stamps('st2')
    values = rig.statuses('st2')[-1]['values']
    # lost clouds between the first update received and the last one of this report: their
    # exposures are behind the last update, hence dropped and counted by now
    resolved = [s for s in relay.dropped_stamps_ns if stamps[0] < s < int(values['last_stamp_ns'])]
    assert len(resolved) >= MIN_UPDATES // 15, (relay.received, relay.dropped_stamps_ns)
    assert not set(relay.dropped_stamps_ns) & set(stamps), 'a lost exposure was used'
    incomplete = int(values.get('drops.incomplete_exposure', 0))
    unmatched = int(values.get('reference_drops.unmatched_exposure', 0))
    # (start-up may add a few of either: exposures before both subscriptions matched)
    assert incomplete >= len(resolved) and unmatched >= len(resolved), (resolved, values)
    figures = check_pair(rig.result(), cfg, scenario, 'st2')
    print(f'with 10 % of st2 stars lost: {figures}, lost {len(relay.dropped_stamps_ns)} of '
          f'{relay.received}')
    assert all(rig.stop(label) == 0 for label in list(rig.running))


# -- a bug in the message path ---------------------------------------------------------------

@contextlib.contextmanager
def _in_process_node(ros_domain_id: int) -> Iterator[AlignmentNode]:
    """An ``AlignmentNode`` of ``config/alignment.yaml`` in this process, on its own context
    (destroyed and shut down after)."""
    import yaml

    doc = yaml.safe_load((CONFIG / 'alignment.yaml').read_text(encoding='utf-8'))
    overrides = [Parameter(k, value=v)
                 for k, v in doc['alignment_node']['ros__parameters'].items()]
    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    node = None
    try:
        node = AlignmentNode(context=context, parameter_overrides=overrides)
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_a_bug_in_the_message_path_does_not_stop_the_node(ros_domain_id: int) -> None:
    """An exception that is not an adapter refusal (a bug in decoding or estimation) drops
    that one message, counted as ``internal_error`` (WARN in the diagnostics); the next
    messages are processed as before. In-process: the node's callbacks called directly."""
    with _in_process_node(ros_domain_id) as node:

        def broken(tracker: str, raw: bytes, receive_ns: int | None, deserialize: Any) -> list:
            raise RuntimeError('a decoder bug')

        scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in ('st1', 'st2')])
        exposures = {t: TrackerSimulator(scenario, t).exposure(5) for t in ('st1', 'st2')}
        node._feed.stars_cdr = broken  # type: ignore[method-assign]
        node._on_stars('st2', serialize_message(stars_to_pointcloud2(
            exposures['st2'].stamp_ns, 'st2', exposures['st2'].stars)))
        del node._feed.stars_cdr  # the class's method again
        assert dict(node.engine.counters['st2']) == {'internal_error': 1}
        status = node.pair_status('st2')
        values = {kv.key: kv.value for kv in status.values}
        assert status.level == bytes([1]) and values['drops.internal_error'] == '1'
        for t, e in exposures.items():
            node._on_attitude(t, serialize_message(
                numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf')))
            node._on_stars(t, serialize_message(stars_to_pointcloud2(e.stamp_ns, t, e.stars)))
        assert node.engine.pairs['st2'].frames == 1


def test_undecodable_bytes_on_a_tracker_topic_are_counted_and_skipped(ros_domain_id: int) -> None:
    """The subscriptions are raw: bytes rclpy cannot deserialize as the topic's type (here a
    truncated cloud and an attitude with a foreign encapsulation header) reach the callback;
    each is dropped and counted as ``undecodable_message`` (not an internal error), and the
    next valid exposure is used. In-process: the node's callbacks called directly."""
    with _in_process_node(ros_domain_id) as node:
        scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in ('st1', 'st2')])
        exposures = {t: TrackerSimulator(scenario, t).exposure(5) for t in ('st1', 'st2')}
        stars = serialize_message(stars_to_pointcloud2(exposures['st2'].stamp_ns, 'st2',
                                                       exposures['st2'].stars))
        attitude = serialize_message(numpy_to_quaternion_stamped(
            exposures['st2'].stamp_ns, exposures['st2'].attitude_xyzw, 'icrf'))
        node._on_stars('st2', stars[:41])                        # cut inside the fields
        node._on_attitude('st2', b'\x07\x07\x00\x00' + attitude[4:])  # unknown encapsulation
        assert dict(node.engine.counters['st2']) == {'undecodable_message': 2}
        values = {kv.key: kv.value for kv in node.pair_status('st2').values}
        assert values['drops.undecodable_message'] == '2'
        for t, e in exposures.items():
            node._on_attitude(t, serialize_message(
                numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf')))
            node._on_stars(t, serialize_message(stars_to_pointcloud2(e.stamp_ns, t, e.stars)))
        assert node.engine.pairs['st2'].frames == 1
        assert 'internal_error' not in node.engine.counters['st2']
