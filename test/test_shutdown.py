"""Shutdown of the four executables: SIGINT, SIGTERM, two SIGINTs 20 ms apart (``ros2 launch``).

Each executable runs as its own process, exactly as ``ros2 run`` runs it
(:func:`startracker_align.demo.node_command`), on a private ``ROS_DOMAIN_ID``, busy when the
signal comes: the simulator publishing, the alignment node estimating (two simulators feeding
it), the recorder writing, the replayer playing. Every case asserts exit code 0, no
``Traceback`` and no "Failed to publish log message to rosout" in the process's output
(``nodes/_main.py`` logs nothing through ``/rosout`` once the context is shut down), and the
executable's own end state:

* ``alignment_node``: the state file is complete and holds the last published estimate -- the
  state loaded from it gives exactly the stamp, θ̂ and P of the last update the test received.
  One more case sends a burst of SIGINTs while the node saves after every update
  (``state_save_period_s`` 0), so signals land in periodic saves and in the final one.
* ``bag_record``: ``metadata.yaml`` written, the bag readable, every message counted in the
  final summary line is in it.
* ``bag_replay``: playback stopped, the final "done" line logged.

Waits are bounded failure guards, never timing assertions.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
import re
import signal
import time
from typing import Any

from geometry_msgs.msg import QuaternionStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from msg_adapters import (ellipsoid_to_numpy, numpy_to_quaternion_stamped,
                          quaternion_stamped_to_numpy)
from startracker_align.bags import BagWriter, open_bag, serialize
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, load_state_file
from startracker_align.demo import NodeProcess, start_node, stop_nodes

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'
RATE_HZ = 20.0
#: Gap between the two SIGINTs of the ``ros2 launch`` case (terminal, then launch), s.
SECOND_SIGINT_AFTER_S = 0.02
#: The signal cases: the signals sent, in order, ``SECOND_SIGINT_AFTER_S`` apart.
SIGNAL_CASES: dict[str, tuple[signal.Signals, ...]] = {
    'SIGINT': (signal.SIGINT,),
    'SIGTERM': (signal.SIGTERM,),
    'SIGINT-SIGINT': (signal.SIGINT, signal.SIGINT),
}
#: The alignment node's extra case: SIGINTs every 2 ms while it saves after every update.
SAVE_BURST = (signal.SIGINT,) * 25
SAVE_BURST_GAP_S = 0.002
#: Failure guards, s.
WAIT_S = 40.0
EXIT_S = 20.0


class Listener:
    """A node in this process on the test's domain, with its own context and executor."""

    def __init__(self, domain_id: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('shutdown_test_listener', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.qos = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)

    def keep(self, msg_type: Any, topic: str, store: dict[int, Any],
             qos: QoSProfile | None = None) -> None:
        """Store every message of ``topic`` under its publication sequence number."""
        def on_message(msg: Any, info: dict[str, Any]) -> None:
            store[info['publication_sequence_number']] = msg
        self.node.create_subscription(msg_type, topic, on_message, qos or self.qos)

    def spin_until(self, condition: Callable[[], bool], what: str,
                   procs: Sequence[NodeProcess], timeout_s: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            dead = {p.label: p.process.poll() for p in procs if p.process.poll() is not None}
            if dead or time.monotonic() > deadline:
                logs = '\n'.join(f'--- {p.label}:\n{p.log_text()[-3000:]}' for p in procs)
                raise AssertionError(f'gave up waiting for {what}; exited: {dead}\n{logs}')
            self.executor.spin_once(timeout_sec=0.05)

    def drain(self, duration_s: float = 1.0) -> None:
        """Take the messages still in flight."""
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def listener(ros_domain_id: int) -> Iterator[Listener]:
    lis = Listener(ros_domain_id)
    yield lis
    lis.close()


@pytest.fixture
def procs() -> Iterator[list[NodeProcess]]:
    """Processes started by a test; any still running at its end is stopped."""
    started: list[NodeProcess] = []
    yield started
    stop_nodes(started)


def send_and_wait(proc: NodeProcess, signals: Sequence[signal.Signals], gap_s: float) -> int:
    """Send ``signals`` ``gap_s`` apart (fewer if it exits meanwhile); its exit code."""
    for k, sig in enumerate(signals):
        if k:
            time.sleep(gap_s)
        if proc.process.poll() is not None:
            break
        proc.process.send_signal(sig)
    return stop_nodes([proc], timeout_s=EXIT_S)[proc.label]  # only waits: it is stopping


def assert_clean_exit(proc: NodeProcess, code: int) -> str:
    """Exit 0, no traceback, nothing logged to /rosout after the context was gone."""
    log = proc.log_text()
    assert code == 0, f'{proc.label}: exit code {code}\n{log}'
    assert 'Traceback' not in log, log
    assert 'Failed to publish log message to rosout' not in log, log
    return log


def start_sim(tracker: str, env: dict[str, str], log_dir: Path) -> NodeProcess:
    return start_node(f'{tracker}_sim', 'star_tracker_sim',
                      ['-r', f'__node:={tracker}_sim', '--params-file',
                       str(CONFIG / f'{tracker}.yaml'), '-p', f'rate_hz:={RATE_HZ!r}'],
                      env, log_dir)


# -- star_tracker_sim --------------------------------------------------------------------------

@pytest.mark.parametrize('case', SIGNAL_CASES)
def test_star_tracker_sim_stops_cleanly(case: str, tmp_path: Path, private_ros_env: dict[str, str],
                                        listener: Listener, procs: list[NodeProcess]) -> None:
    """The simulator, publishing at 20 Hz, stops with exit 0 on every signal case."""
    received: dict[int, QuaternionStamped] = {}
    listener.keep(QuaternionStamped, '/st1/attitude', received)
    procs.append(start_sim('st1', private_ros_env, tmp_path / 'logs'))
    listener.spin_until(lambda: len(received) >= 5, 'st1 attitudes', procs)
    code = send_and_wait(procs[0], SIGNAL_CASES[case], SECOND_SIGINT_AFTER_S)
    assert_clean_exit(procs[0], code)


# -- alignment_node ----------------------------------------------------------------------------

ALIGNMENT_CASES = {**SIGNAL_CASES, 'SIGINT-burst-during-saves': SAVE_BURST}


@pytest.mark.parametrize('case', ALIGNMENT_CASES)
def test_alignment_node_stops_cleanly_and_saves_the_last_estimate(
        case: str, tmp_path: Path, private_ros_env: dict[str, str], listener: Listener,
        procs: list[NodeProcess]) -> None:
    """st1, st2 simulators feeding the node; the signals come while it estimates. Exit 0, and
    the state file holds exactly the last estimate published (stamp, θ̂, P)."""
    params = CONFIG / 'alignment.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    (name,) = cfg.trackers
    misalignment: dict[int, QuaternionStamped] = {}
    ellipsoid: dict[int, Float64MultiArray] = {}
    listener.keep(QuaternionStamped, f'/alignment/{name}/misalignment', misalignment)
    listener.keep(Float64MultiArray, f'/alignment/{name}/ellipsoid', ellipsoid)
    state_file = tmp_path / 'state.json'
    save_period_s = 0.0 if case == 'SIGINT-burst-during-saves' else 1.0
    for t in cfg.all_trackers:
        procs.append(start_sim(t, private_ros_env, tmp_path / 'logs'))
    node = start_node('alignment_node', 'alignment_node',
                      ['--params-file', str(params), '-p', f'state_file:={state_file}',
                       '-p', f'state_save_period_s:={save_period_s!r}'],
                      private_ros_env, tmp_path / 'logs')
    procs.append(node)

    def complete() -> list[int]:
        return sorted(set(misalignment) & set(ellipsoid))

    listener.spin_until(lambda: len(complete()) >= 20, f'20 updates of {name}', procs)
    gap_s = SAVE_BURST_GAP_S if case == 'SIGINT-burst-during-saves' else SECOND_SIGINT_AFTER_S
    code = send_and_wait(node, ALIGNMENT_CASES[case], gap_s)
    listener.drain()
    log = assert_clean_exit(node, code)

    state = load_state_file(state_file)  # complete JSON, or StateError
    engine = AlignmentEngine(cfg)
    engine.load_state_dict(state)
    (saved,) = engine.outputs()
    last = complete()[-1]
    stamp_ns, q_err = quaternion_stamped_to_numpy(misalignment[last])
    assert saved.frames == engine.pairs[name].frames >= len(complete())
    assert saved.stamp_ns == stamp_ns, (saved.stamp_ns, stamp_ns, log[-3000:])
    np.testing.assert_array_equal(saved.misalignment_xyzw, q_err)
    np.testing.assert_array_equal(saved.ellipsoid_rad2, ellipsoid_to_numpy(ellipsoid[last]))


# -- bag_record --------------------------------------------------------------------------------

_SUMMARY = re.compile(r'recorded (\d+) messages, .*; bag closed: ')


@pytest.mark.parametrize('case', SIGNAL_CASES)
def test_bag_record_closes_the_bag(case: str, tmp_path: Path, private_ros_env: dict[str, str],
                                   listener: Listener, procs: list[NodeProcess]) -> None:
    """The recorder, writing st1's topics, closes its bag on every signal case: metadata
    written, every message of the final count readable."""
    bag = tmp_path / 'bag'
    procs.append(start_sim('st1', private_ros_env, tmp_path / 'logs'))
    recorder = start_node('bag_record', 'bag_record', [], private_ros_env, tmp_path / 'logs',
                          args=['-o', str(bag), '--discovery-period-s', '0.2',
                                '--progress-period-s', '0.2', '/st1/attitude', '/st1/stars'])
    procs.append(recorder)
    listener.spin_until(lambda: re.search(r'recorded [1-9]\d* messages',
                                          recorder.log_text()) is not None,
                        'bag_record to record', procs)
    code = send_and_wait(recorder, SIGNAL_CASES[case], SECOND_SIGINT_AFTER_S)
    log = assert_clean_exit(recorder, code)
    summary = _SUMMARY.search(log)
    assert summary is not None, log
    assert (bag / 'metadata.yaml').is_file()
    with open_bag(bag) as reader:
        count = sum(1 for _ in reader.messages())
        assert sum(reader.message_counts.values()) == count
    assert count == int(summary.group(1)) > 0


# -- bag_replay --------------------------------------------------------------------------------

@pytest.mark.parametrize('case', SIGNAL_CASES)
def test_bag_replay_stops_cleanly(case: str, tmp_path: Path, private_ros_env: dict[str, str],
                                  listener: Listener, procs: list[NodeProcess]) -> None:
    """The replayer, in the middle of a 60 s bag, stops on every signal case."""
    bag = tmp_path / 'bag'
    t0_ns = 1_700_000_000 * 10**9
    with BagWriter(bag) as writer:
        writer.add_topic('/st1/attitude', 'geometry_msgs/msg/QuaternionStamped')
        for k in range(600):
            stamp_ns = t0_ns + k * 100_000_000
            msg = numpy_to_quaternion_stamped(stamp_ns, np.array([0.0, 0.0, 0.0, 1.0]), 'icrf')
            writer.write('/st1/attitude', serialize(msg), stamp_ns)
    received: dict[int, QuaternionStamped] = {}
    listener.keep(QuaternionStamped, '/st1/attitude', received)
    player = start_node('bag_replay', 'bag_replay', [], private_ros_env, tmp_path / 'logs',
                        args=[str(bag)])
    procs.append(player)
    listener.spin_until(lambda: len(received) >= 3, 'replayed attitudes', procs)
    code = send_and_wait(player, SIGNAL_CASES[case], SECOND_SIGINT_AFTER_S)
    log = assert_clean_exit(player, code)
    assert re.search(r'done: published \d+ of 600 messages', log), log


def test_stop_request_only_notes_the_signal() -> None:
    """The handler itself: a SIGINT raised in this process sets the flag, raises nothing."""
    from startracker_align.nodes._main import STOP_SIGNALS, StopRequest

    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    try:
        stop = StopRequest()
        stop.install()
        assert not stop.requested
        signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGINT)
        assert stop.signum == signal.SIGTERM  # the first one is kept
        StopRequest.ignore_further()
        assert all(signal.getsignal(s) == signal.SIG_IGN for s in STOP_SIGNALS)
        signal.raise_signal(signal.SIGINT)  # ignored: the test goes on
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
