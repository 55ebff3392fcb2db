"""bag_record / bag_replay end to end: in-test publisher and subscriber, tools as subprocesses.

Each test runs on its own ROS_DOMAIN_ID with localhost discovery (conftest fixtures). Timing is
never asserted tightly: waits are bounded by generous deadlines, and the replay timing check
only rules out "all at once" and "far too slow".
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from startracker_align.bags import deserialize, open_bag, serialize  # noqa: E402
from startracker_align.nodes.bag_record import (  # noqa: E402
    is_contract_topic,
    select_topics,
    subscription_qos,
)
from startracker_align.nodes.bag_replay import parse_remaps, split_remap_options  # noqa: E402

pytestmark = pytest.mark.ros

REPO_ROOT = Path(__file__).resolve().parent.parent
PERIOD_S = 0.05
N_EXPOSURES = 12


# ------------------------------------------------------------------------------------------
# pure helpers of the nodes (no DDS)
# ------------------------------------------------------------------------------------------


def test_default_topic_selection_by_name_and_type() -> None:
    graph = [
        ('/st1/attitude', ['geometry_msgs/msg/QuaternionStamped']),
        ('/st1/stars', ['sensor_msgs/msg/PointCloud2']),
        ('/st2/attitude', ['std_msgs/msg/String']),  # wrong type: not a tracker topic
        ('/alignment/st2/ellipsoid', ['std_msgs/msg/Float64MultiArray']),
        ('/diagnostics', ['diagnostic_msgs/msg/DiagnosticArray']),
        ('/chatter', ['std_msgs/msg/String']),
        ('/alignment/x', ['std_msgs/msg/String', 'std_msgs/msg/Int32']),  # two types
    ]
    chosen, problems = select_topics(graph)
    assert chosen == {
        '/st1/attitude': 'geometry_msgs/msg/QuaternionStamped',
        '/st1/stars': 'sensor_msgs/msg/PointCloud2',
        '/alignment/st2/ellipsoid': 'std_msgs/msg/Float64MultiArray',
        '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    }
    assert len(problems) == 1 and problems[0].startswith('/alignment/x: skipped')
    assert select_topics(graph, explicit=['/chatter'])[0] == {'/chatter': 'std_msgs/msg/String'}
    assert set(select_topics(graph, record_all=True)[0]) == {t for t, _ in graph} - {
        '/alignment/x'
    }
    assert not is_contract_topic('/a/b/attitude', 'geometry_msgs/msg/QuaternionStamped')


def test_subscription_qos_adapts_to_publishers() -> None:
    reliable = QoSProfile(depth=10)
    assert subscription_qos([reliable]).reliability.name == 'RELIABLE'
    assert subscription_qos([reliable, qos_profile_sensor_data]).reliability.name == 'BEST_EFFORT'
    latched = QoSProfile(depth=1, durability=2 - 1)  # TRANSIENT_LOCAL
    assert subscription_qos([latched]).durability.name == 'TRANSIENT_LOCAL'
    assert subscription_qos([latched, reliable]).durability.name == 'VOLATILE'


def test_remap_options_are_taken_out_before_ros_parses_argv() -> None:
    argv = ['bag_replay', 'bag', '--remap', '/a:=/b', '--remap=/c:=/d', '--ros-args', '-r',
            '__node:=x']
    rest, remaps = split_remap_options(argv)
    assert rest == ['bag_replay', 'bag', '--ros-args', '-r', '__node:=x']
    assert remaps == ['--remap=/a:=/b', '--remap=/c:=/d']


def test_parse_remaps() -> None:
    assert parse_remaps(['/a:=/b', '/st1/stars:=/x/stars']) == {
        '/a': '/b',
        '/st1/stars': '/x/stars',
    }
    with pytest.raises(ValueError, match="expected a remap rule '/from:=/to', got 'a=b'"):
        parse_remaps(['a=b'])


# ------------------------------------------------------------------------------------------
# multi-process helpers
# ------------------------------------------------------------------------------------------


def _cloud(stamp_ns: int, frame: str, rng: np.random.Generator) -> PointCloud2:
    msg = PointCloud2()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.header.frame_id = frame
    names = ['x', 'y', 'z', 'cat_x', 'cat_y', 'cat_z']
    msg.fields = [
        PointField(name=n, offset=8 * i, datatype=PointField.FLOAT64, count=1)
        for i, n in enumerate(names)
    ] + [
        PointField(name='star_id', offset=48, datatype=PointField.UINT32, count=1),
        PointField(name='magnitude', offset=52, datatype=PointField.FLOAT32, count=1),
    ]
    m = 4
    msg.height, msg.width, msg.point_step, msg.row_step = 1, m, 56, 56 * m
    msg.is_dense = True
    msg.data = rng.bytes(56 * m)
    return msg


def _attitude(stamp_ns: int) -> QuaternionStamped:
    msg = QuaternionStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.header.frame_id = 'icrf'
    msg.quaternion.w = 1.0
    return msg


class RosHarness:
    """An rclpy context + node on the test's private domain, spun in a background thread."""

    def __init__(self, domain_id: int, name: str) -> None:
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # context shut down while waiting
                return

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=2.0)


def _wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out after {timeout_s} s waiting for {what}')
        time.sleep(0.05)


class LineCollector:
    """Collect a subprocess's output lines in a thread (never blocks the pipe)."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line.rstrip('\n'))

    def text(self) -> str:
        return '\n'.join(self.lines)


def _start(
    module: str, args: list[str], env: dict[str, str]
) -> tuple[subprocess.Popen, LineCollector]:
    proc = subprocess.Popen(
        [sys.executable, '-m', module, *args],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    return proc, LineCollector(proc.stdout)


def _stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


def _strip_alignment_padding(wire: bytes, sent: bytes) -> bytes:
    """``wire`` minus the 0..3 zero bytes the middleware may append to reach a multiple of 4."""
    extra = wire[len(sent):]
    assert len(extra) < 4 and extra == bytes(len(extra))
    assert len(extra) == 0 or len(wire) % 4 == 0
    return wire[: len(sent)]


def _record_scenario(
    tmp_path: Path, env: dict[str, str], domain_id: int, extra_args: list[str], sig: int,
    late_best_effort_publisher: bool = False,
) -> tuple[Path, dict[str, list[bytes]], list[float], str]:
    """Publish a short scenario while bag_record runs; stop it with ``sig``.

    Returns the bag, the bytes handed to ``publish`` per topic, the send times and the
    recorder's output. ``late_best_effort_publisher``: once recording runs, a best-effort
    publisher joins ``/diagnostics`` (it publishes nothing; the recorder must note its QoS).
    """
    bag = tmp_path / 'recorded'
    pub_side = RosHarness(domain_id, 'scenario_publisher')
    rng = np.random.default_rng(11)
    try:
        node = pub_side.node
        reliable = QoSProfile(depth=100)
        pubs = {
            '/st1/attitude': node.create_publisher(QuaternionStamped, '/st1/attitude', reliable),
            '/st1/stars': node.create_publisher(PointCloud2, '/st1/stars', reliable),
            '/st2/attitude': node.create_publisher(QuaternionStamped, '/st2/attitude', reliable),
            '/st2/stars': node.create_publisher(PointCloud2, '/st2/stars', reliable),
            '/diagnostics': node.create_publisher(DiagnosticArray, '/diagnostics', reliable),
        }
        chatter = node.create_publisher(String, '/chatter', reliable)  # not a contract topic
        proc, out = _start(
            'startracker_align.nodes.bag_record',
            ['-o', str(bag), '--discovery-period-s', '0.2', '--progress-period-s', '0.2',
             *extra_args],
            env,
        )
        try:
            _wait_until(
                lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()),
                20.0,
                'bag_record to subscribe to every contract topic',
            )
            if late_best_effort_publisher:
                node.create_publisher(DiagnosticArray, '/diagnostics', qos_profile_sensor_data)
                _wait_until(lambda: 'a best-effort publisher appeared' in out.text(), 15.0,
                            'bag_record to notice the late best-effort publisher')
            sent: dict[str, list[bytes]] = defaultdict(list)
            send_times: list[float] = []
            t0 = 1_700_000_000 * 10**9
            for k in range(N_EXPOSURES):
                stamp = t0 + k * 100_000_000
                msgs = {
                    '/st1/attitude': _attitude(stamp),
                    '/st1/stars': _cloud(stamp, 'st1', rng),
                    '/st2/attitude': _attitude(stamp),
                    '/st2/stars': _cloud(stamp, 'st2', rng),
                }
                if k % 3 == 0:
                    d = DiagnosticArray()
                    d.header.stamp = msgs['/st1/attitude'].header.stamp
                    d.status = [DiagnosticStatus(name='alignment: st1-st2', message=f'k={k}')]
                    msgs['/diagnostics'] = d
                send_times.append(time.monotonic())
                for topic, msg in msgs.items():
                    data = serialize(msg)
                    pubs[topic].publish(data)  # raw bytes: the recorder must keep exactly these
                    sent[topic].append(data)
                chatter.publish(String(data='not recorded'))
                time.sleep(PERIOD_S)
            total = sum(len(v) for v in sent.values())
            _wait_until(
                lambda: f'recorded {total} messages' in out.text(),
                15.0,
                f'the progress line to report {total} messages',
            )
        finally:
            code = _stop(proc, sig)
        assert code == 0, out.text()
    finally:
        pub_side.close()
    return bag, sent, send_times, out.text()


# ------------------------------------------------------------------------------------------
# the end-to-end tests
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ('storage', 'sig'),
    [('mcap', signal.SIGINT), ('sqlite3', signal.SIGTERM)],
    ids=['mcap-SIGINT', 'sqlite3-SIGTERM'],
)
def test_record_then_replay(
    tmp_path: Path, private_ros_env: dict[str, str], ros_domain_id: int, storage: str, sig: int
) -> None:
    bag, sent, send_times, log = _record_scenario(
        tmp_path, private_ros_env, ros_domain_id, ['--storage', storage], sig
    )
    # --- the bag: metadata written on the signal, every message, exact bytes ---------------
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == storage
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == {t: len(v) for t, v in sent.items()}, log
    for entry in meta['topics_with_message_count']:
        (qos,) = entry['topic_metadata']['offered_qos_profiles']
        # DDS discovery carries reliability/durability, not history/depth (rosbag2 alike)
        assert qos['reliability'] == 'reliable' and qos['durability'] == 'volatile'
        assert entry['topic_metadata']['type_description_hash'].startswith('RIHS01_')
    with open_bag(bag) as reader:
        assert reader.storage == storage
        recorded: dict[str, list[bytes]] = defaultdict(list)
        log_times = []
        for m in reader.messages():
            recorded[m.topic].append(m.cdr_bytes)
            log_times.append(m.log_time_ns)
    # the bytes the middleware delivered, in the same per-topic order: the published bytes,
    # plus (inter-process Fast DDS) 0..3 zero bytes padding the payload to a multiple of 4
    assert {
        t: [_strip_alignment_padding(w, s) for w, s in zip(v, sent[t], strict=True)]
        for t, v in recorded.items()
    } == dict(sent)
    assert log_times == sorted(log_times)
    span_rec_s = (log_times[-1] - log_times[0]) / 1e9
    assert span_rec_s > 0.5 * (send_times[-1] - send_times[0])

    # --- replay into a subscriber: same bytes, same stamps, relative timing ------------------
    sub_side = RosHarness(ros_domain_id, 'replay_listener')
    received: dict[str, list[tuple[bytes, float]]] = defaultdict(list)
    try:
        remap = {'/st1/stars': '/replayed/st1/stars'}
        listen = {t: remap.get(t, t) for t in sent}
        types = {'attitude': QuaternionStamped, 'stars': PointCloud2}
        for src, dst in listen.items():
            cls = DiagnosticArray if src == '/diagnostics' else types[src.rsplit('/', 1)[1]]

            def on_msg(data: bytes, src: str = src) -> None:
                received[src].append((data, time.monotonic()))

            sub_side.node.create_subscription(cls, dst, on_msg, QoSProfile(depth=100), raw=True)
        rate = 2.0
        proc, out = _start(
            'startracker_align.nodes.bag_replay',
            [str(bag), '--rate', str(rate), '--wait-for-subscribers', '1',
             '--remap', '/st1/stars:=/replayed/st1/stars', '--progress-period-s', '0.5'],
            private_ros_env,
        )
        try:
            code = proc.wait(timeout=30.0)
        finally:
            if proc.poll() is None:
                _stop(proc)
        assert code == 0, out.text()
        total = sum(len(v) for v in sent.values())
        _wait_until(
            lambda: sum(len(v) for v in received.values()) >= total, 10.0, 'replayed messages'
        )
    finally:
        sub_side.close()
    assert f'done: published {total} of {total} messages' in out.text()
    # replayed bytes are the bag's bytes (stamps included), per topic in order
    assert {t: [d for d, _ in v] for t, v in received.items()} == dict(recorded)
    msgtypes = {t: m for t, m in zip(reader.topics, reader.topics.values())}
    for topic, items in received.items():
        for (data, _), orig in zip(items, sent[topic], strict=True):
            got = deserialize(msgtypes[topic], data)
            assert got.header.stamp == deserialize(msgtypes[topic], orig).header.stamp
    arrivals = sorted(t for v in received.values() for _, t in v)
    span_replay_s = arrivals[-1] - arrivals[0]
    expected_s = span_rec_s / rate
    assert 0.4 * expected_s < span_replay_s < expected_s + 5.0, (span_replay_s, expected_s)


def test_record_splits_by_duration_and_notes_late_publishers(
    tmp_path: Path, private_ros_env: dict[str, str], ros_domain_id: int
) -> None:
    bag, sent, _, log = _record_scenario(
        tmp_path, private_ros_env, ros_domain_id, ['--max-bag-duration', '0.25'], signal.SIGINT,
        late_best_effort_publisher=True,
    )
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    (diag,) = [t['topic_metadata'] for t in meta['topics_with_message_count']
               if t['topic_metadata']['name'] == '/diagnostics']
    assert [q['reliability'] for q in diag['offered_qos_profiles']] == ['reliable', 'best_effort']
    assert len(meta['relative_file_paths']) >= 2, log
    assert all((bag / f).is_file() for f in meta['relative_file_paths'])
    with open_bag(bag) as reader:
        recorded: dict[str, list[bytes]] = defaultdict(list)
        for m in reader.messages():
            recorded[m.topic].append(m.cdr_bytes)
    assert {
        t: [_strip_alignment_padding(w, s) for w, s in zip(v, sent[t], strict=True)]
        for t, v in recorded.items()
    } == dict(sent)


def test_replay_loop_and_start_offset(
    tmp_path: Path, private_ros_env: dict[str, str], ros_domain_id: int
) -> None:
    from startracker_align.bags import BagWriter

    bag = tmp_path / 'bag'
    t0 = 5 * 10**9
    sent = []
    with BagWriter(bag, 'sqlite3') as w:
        w.add_topic('/st1/attitude', 'geometry_msgs/msg/QuaternionStamped', [QoSProfile(depth=10)])
        for k in range(6):
            data = serialize(_attitude(t0 + k * 100_000_000))
            w.write('/st1/attitude', data, t0 + k * 100_000_000)
            sent.append(data)
    sub_side = RosHarness(ros_domain_id, 'loop_listener')
    received: list[bytes] = []
    try:
        sub_side.node.create_subscription(
            QuaternionStamped, '/st1/attitude', received.append, QoSProfile(depth=100), raw=True)
        # skip the first 0.25 s of the bag: messages k = 3, 4, 5, played again and again
        proc, out = _start(
            'startracker_align.nodes.bag_replay',
            [str(bag), '--loop', '--rate', '4', '--start-offset', '0.25',
             '--wait-for-subscribers', '1'],
            private_ros_env,
        )
        try:
            _wait_until(lambda: len(received) >= 9, 20.0, 'three loops of the bag')
        finally:
            code = _stop(proc, signal.SIGINT)
        assert code == 0, out.text()
    finally:
        sub_side.close()
    assert received[:9] == sent[3:] * 3
    assert 'done: published' in out.text()


def test_replay_rejects_unknown_topic(tmp_path: Path, private_ros_env: dict[str, str]) -> None:
    from startracker_align.bags import BagWriter

    with BagWriter(tmp_path / 'bag') as w:
        w.add_topic('/st1/attitude', 'geometry_msgs/msg/QuaternionStamped')
        w.write('/st1/attitude', serialize(_attitude(5)), 5)
    res = subprocess.run(
        [sys.executable, '-m', 'startracker_align.nodes.bag_replay', str(tmp_path / 'bag'),
         '--topics', '/nope'],
        cwd=REPO_ROOT, env=private_ros_env, capture_output=True, text=True, timeout=30,
    )
    assert res.returncode == 2
    assert 'topics not in the bag: /nope' in res.stderr
    assert 'Traceback' not in res.stderr


def test_record_refuses_existing_output(tmp_path: Path, private_ros_env: dict[str, str]) -> None:
    (tmp_path / 'exists').mkdir()
    res = subprocess.run(
        [sys.executable, '-m', 'startracker_align.nodes.bag_record',
         '-o', str(tmp_path / 'exists')],
        cwd=REPO_ROOT, env=private_ros_env, capture_output=True, text=True, timeout=30,
    )
    assert res.returncode == 2
    assert 'exists already' in res.stderr and 'Traceback' not in res.stderr
    assert os.listdir(tmp_path / 'exists') == []
