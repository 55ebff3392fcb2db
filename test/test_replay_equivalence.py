"""Replay equals offline: ``alignment_node`` fed by ``bag_replay`` gives, bit for bit, the estimate
``startracker-align process`` computes from the same bag.

The multi-process test writes an 8 s paper-scenario bag with ``startracker-align simulate``,
processes it with ``startracker-align process`` (default decoder: the built-in CDR reader), then
runs ``alignment_node`` (``config/alignment.yaml``) and ``bag_replay`` of the same bag as
processes on a private ROS domain and compares what the node publishes with the offline result:
the final ``/alignment/st2/misalignment`` and ``/alignment/st2/ellipsoid`` against the JSON's
``misalignment_xyzw`` / ``ellipsoid_rad2`` (float64 through JSON with repr is exact), every
update of the run against the offline history, and every fused attitude
(``/alignment/attitude`` + ``/alignment/attitude_covariance``) against the rows of
``process --attitude`` (floats by repr: exact) and the offline run's full covariance matrices.

The node's tracker subscriptions are made RELIABLE for this run (its
``qos_overrides./<topic>.subscription.reliability`` parameters; by default they are best
effort): the claim is about the estimate for the same message sequence, so the transport must
not lose any; the test checks that the node produced exactly as many updates as the offline run.

The unit tests below prove the premise that the offline decoders agree with rclpy, which is
what the node's subscriptions use: the built-in reader
(:func:`startracker_align.bags.decode_tracker_message`) gives rclpy's values for the two tracker
types, in little- and big-endian CDR, for random layouts, and leaves what it does not take as
plain CDR to rclpy. The last test runs the bag throughput benchmark on a small bag; its own
checks are equivalences of the same kind.
"""

from __future__ import annotations

import array
from functools import partial
import csv
import json
from pathlib import Path
import struct
import subprocess
import sys
import time
from typing import Any

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import Quaternion, QuaternionStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_msgs.msg import Float64MultiArray, Header  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402

from startracker_align.bags import (  # noqa: E402
    ATTITUDE_MSGTYPE,
    STARS_MSGTYPE,
    BagError,
    CdrPointCloud2,
    CdrQuaternionStamped,
    decode_tracker_message,
    deserialize,
    jazzy_typestore,
    open_bag,
    serialize,
)
from startracker_align.core.config import AlignmentConfig  # noqa: E402
from startracker_align.core.simulator import load_scenario  # noqa: E402
from startracker_align.demo import child_environment, node_command, start_node, stop_nodes  # noqa: E402,E501
from msg_adapters import (  # noqa: E402
    ellipsoid_to_numpy,
    quaternion_stamped_to_numpy,
)
from startracker_align.offline.process import process_bag  # noqa: E402
from startracker_align.offline.simulate import write_scenario_bag  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
PARAMS = REPO / 'config' / 'alignment.yaml'
DURATION_S = 8.0  # 80 exposures of the paper scenario (10 Hz)
#: Playback speed of bag_replay: 20 exposures/s, far below what the node handles.
REPLAY_RATE = 2.0
#: Failure guard for the multi-process part (start-up and discovery included).
RUN_DEADLINE_S = 45.0
TRACKER_TOPICS = ('/st1/attitude', '/st1/stars', '/st2/attitude', '/st2/stars')


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def run_cli(*args: str | Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'startracker_align.cli', *map(str, args)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def plain(msg: Any) -> Any:
    """A message (rclpy or the built-in reader's named tuples) as nested plain values, with the
    Python type name of every leaf, so that two decoders can be compared exactly."""
    if hasattr(msg, 'get_fields_and_field_types'):
        return {name: plain(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if hasattr(msg, '_fields'):  # the built-in reader's named tuples
        return {name: plain(getattr(msg, name)) for name in msg._fields}
    if isinstance(msg, (list, tuple)):
        return [plain(v) for v in msg]
    if isinstance(msg, (array.array, memoryview, bytes)):
        return ('bytes', bytes(msg))
    if isinstance(msg, float):  # the bits, so that NaN equals NaN
        return ('float', struct.pack('<d', msg))
    return (type(msg).__name__, msg)


def assert_same_decoding(data: bytes, msgtype: str) -> None:
    """The built-in reader and rclpy decode ``data`` alike: same values, or both refuse it."""
    try:
        expected = plain(deserialize(msgtype, data, 'rclpy'))
    except BagError as exc:
        with pytest.raises(BagError) as info:
            decode_tracker_message(msgtype, data)
        assert str(info.value) == str(exc)
        return
    assert plain(decode_tracker_message(msgtype, data)) == expected


def to_rosbags(store: Any, msg: Any) -> Any:
    """An rclpy message as the rosbags typestore's dataclass (recursive, by field name)."""
    cls = store.types[f'{type(msg).__module__.split(".")[0]}/msg/{type(msg).__name__}']
    values = []
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        if hasattr(v, 'get_fields_and_field_types'):
            v = to_rosbags(store, v)
        elif isinstance(v, list):
            v = [to_rosbags(store, x) if hasattr(x, 'get_fields_and_field_types') else x
                 for x in v]
        elif isinstance(v, array.array):
            v = np.frombuffer(v.tobytes(), dtype=np.uint8)
        values.append(v)
    return cls(*values)


def big_endian(msg: Any, msgtype: str) -> bytes:
    """CDR bytes of ``msg`` with the big-endian encapsulation (rosbags' serializer)."""
    store = jazzy_typestore()
    return bytes(store.serialize_cdr(to_rosbags(store, msg), msgtype, little_endian=False))


# ------------------------------------------------------------------------------------------
# the built-in reader agrees with rclpy (no DDS)
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def paper_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp('equivalence') / 'paper'
    write_scenario_bag(load_scenario('paper'), 2.0, bag, 'mcap')
    return bag


def test_builtin_reader_equals_rclpy_on_a_simulated_bag(paper_bag: Path) -> None:
    with open_bag(paper_bag) as bag:
        msgs = list(bag.messages())
    assert len(msgs) == 4 * 20
    for m in msgs:
        decoded = decode_tracker_message(m.msgtype, m.cdr_bytes)
        assert isinstance(decoded, CdrQuaternionStamped if m.msgtype == ATTITUDE_MSGTYPE
                          else CdrPointCloud2)  # the fast path, not the rclpy fallback
        assert plain(decoded) == plain(deserialize(m.msgtype, m.cdr_bytes, 'rclpy'))
        # big-endian CDR of the same message decodes to the same values
        msg = deserialize(m.msgtype, m.cdr_bytes)
        be = big_endian(msg, m.msgtype)
        assert be[:2] == b'\x00\x00'
        assert plain(decode_tracker_message(m.msgtype, be)) == plain(msg)
        # middleware alignment padding after the message is ignored, as by rclpy
        assert plain(decode_tracker_message(m.msgtype, m.cdr_bytes + b'\x00\x00')) == plain(msg)


def test_process_decoders_give_identical_histories(paper_bag: Path) -> None:
    cfg = AlignmentConfig.from_yaml(PARAMS)
    runs = {d: process_bag(paper_bag, cfg, d) for d in ('builtin', 'rclpy', 'rosbags')}
    ref = runs['rclpy'].history
    assert len(ref) == 20
    for decoder, result in runs.items():
        assert [(u.stamp_ns, u.misalignment_xyzw.tolist(), u.ellipsoid_rad2.tolist(),
                 u.relative_attitude_xyzw.tolist()) for u in result.history] == \
               [(u.stamp_ns, u.misalignment_xyzw.tolist(), u.ellipsoid_rad2.tolist(),
                 u.relative_attitude_xyzw.tolist()) for u in ref], decoder
    with pytest.raises(BagError, match="unknown decoder 'fast': expected one of builtin, rclpy"):
        process_bag(paper_bag, cfg, 'fast')


_names = st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\x00'),
                 max_size=12)


@st.composite
def random_tracker_messages(draw: Any) -> tuple[Any, str]:
    """A QuaternionStamped or a PointCloud2 with arbitrary (not necessarily contract-valid)
    header, layout, field names and data."""
    header = Header(stamp=Time(sec=draw(st.integers(-2**31, 2**31 - 1)),
                               nanosec=draw(st.integers(0, 2**32 - 1))),
                    frame_id=draw(_names))
    if draw(st.booleans()):
        q = [draw(st.floats(allow_nan=True, allow_infinity=True)) for _ in range(4)]
        return QuaternionStamped(header=header, quaternion=Quaternion(
            x=q[0], y=q[1], z=q[2], w=q[3])), ATTITUDE_MSGTYPE
    fields = [PointField(name=draw(_names), offset=draw(st.integers(0, 2**32 - 1)),
                         datatype=draw(st.integers(0, 255)),
                         count=draw(st.integers(0, 2**32 - 1)))
              for _ in range(draw(st.integers(0, 9)))]
    return PointCloud2(
        header=header, height=draw(st.integers(0, 2**32 - 1)),
        width=draw(st.integers(0, 2**32 - 1)), fields=fields,
        is_bigendian=draw(st.booleans()), point_step=draw(st.integers(0, 2**32 - 1)),
        row_step=draw(st.integers(0, 2**32 - 1)),
        data=array.array('B', draw(st.binary(max_size=200))),
        is_dense=draw(st.booleans())), STARS_MSGTYPE


@settings(max_examples=150)
@given(random_tracker_messages(), st.booleans())
def test_builtin_reader_equals_rclpy_on_random_messages(case: tuple[Any, str],
                                                        big: bool) -> None:
    msg, msgtype = case
    data = big_endian(msg, msgtype) if big else serialize(msg)
    assert plain(decode_tracker_message(msgtype, data)) == plain(msg)
    assert_same_decoding(data, msgtype)


@settings(max_examples=150)
@given(st.data())
def test_builtin_reader_leaves_malformed_bytes_to_rclpy(data: st.DataObject) -> None:
    """Truncated, bit-flipped or other-encapsulation bytes: the same values as rclpy, or the
    same BagError."""
    msg, msgtype = data.draw(random_tracker_messages())
    raw = bytearray(serialize(msg))
    how = data.draw(st.sampled_from(['truncate', 'flip', 'encapsulation']))
    if how == 'truncate':
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif how == 'flip':
        i = data.draw(st.integers(4, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    else:
        raw[1] = data.draw(st.integers(2, 255))
    assert_same_decoding(bytes(raw), msgtype)


def test_builtin_reader_odd_but_plain_values() -> None:
    """Empty frame id, no fields, empty data, non-ASCII names: all on the fast path."""
    cloud = PointCloud2(header=Header(frame_id=''), fields=[], data=array.array('B'))
    data = serialize(cloud)
    assert isinstance(decode_tracker_message(STARS_MSGTYPE, data), CdrPointCloud2)
    assert plain(decode_tracker_message(STARS_MSGTYPE, data)) == plain(cloud)
    cloud.fields = [PointField(name='étoile', offset=3, datatype=7, count=1)]
    cloud.header.frame_id = 'трекер'
    assert plain(decode_tracker_message(STARS_MSGTYPE, serialize(cloud))) == plain(cloud)
    assert_same_decoding(serialize(QuaternionStamped()), ATTITUDE_MSGTYPE)
    # a bool byte other than 0/1 is left to rclpy (Fast-CDR refuses it)
    raw = bytearray(serialize(PointCloud2(is_dense=True)))
    assert raw[-1] == 1  # is_dense is the last byte
    raw[-1] = 2
    assert_same_decoding(bytes(raw), STARS_MSGTYPE)


# ------------------------------------------------------------------------------------------
# the node fed by bag_replay equals offline processing (multi-process)
# ------------------------------------------------------------------------------------------


def _keep(store: dict[int, Any], msg: Any, info: dict[str, Any]) -> None:
    store[info['publication_sequence_number']] = msg


def test_alignment_node_fed_by_bag_replay_equals_offline_processing(
        tmp_path: Path, private_ros_env: dict[str, str], ros_domain_id: int) -> None:
    env = child_environment(ros_domain_id, private_ros_env)
    bag = tmp_path / 'paper_8s'
    res = run_cli('simulate', '--params', PARAMS, '--duration', DURATION_S, '--out', bag,
                  env=env)
    assert res.returncode == 0, res.stderr
    out_json, out_attitude = tmp_path / 'offline.json', tmp_path / 'attitude.csv'
    res = run_cli('process', bag, '--params', PARAMS, '--output', out_json,
                  '--attitude', out_attitude, env=env)
    assert res.returncode == 0, res.stderr
    offline = json.loads(out_json.read_text())['trackers']['st2']
    with out_attitude.open(newline='') as f:
        attitude_rows = list(csv.reader(f))[1:]
    # every update and fused attitude of the offline run, for the step-by-step comparison
    offline_run = process_bag(bag, AlignmentConfig.from_yaml(PARAMS))
    history = offline_run.history
    assert offline['frames'] == len(history) == int(round(DURATION_S * 10))
    assert len(attitude_rows) == len(offline_run.attitudes) == len(history)
    with open_bag(bag) as reader:
        n_messages = reader.message_count

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    misalignment: dict[int, QuaternionStamped] = {}
    relative: dict[int, QuaternionStamped] = {}
    ellipsoid: dict[int, Float64MultiArray] = {}
    attitude: dict[int, QuaternionStamped] = {}
    covariance: dict[int, Float64MultiArray] = {}
    nodes = []
    replay = None
    codes: dict[str, int] = {}
    try:
        collector = Node('replay_equivalence_collector', context=context)
        qos = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
        subs = [
            collector.create_subscription(QuaternionStamped, '/alignment/st2/misalignment',
                                          partial(_keep, misalignment), qos),
            collector.create_subscription(QuaternionStamped, '/alignment/st2/relative_attitude',
                                          partial(_keep, relative), qos),
            collector.create_subscription(Float64MultiArray, '/alignment/st2/ellipsoid',
                                          partial(_keep, ellipsoid), qos),
            collector.create_subscription(QuaternionStamped, '/alignment/attitude',
                                          partial(_keep, attitude), qos),
            collector.create_subscription(Float64MultiArray, '/alignment/attitude_covariance',
                                          partial(_keep, covariance), qos),
        ]
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(collector)
        reliable_inputs = [f'qos_overrides.{t}.subscription.reliability:=reliable'
                           for t in TRACKER_TOPICS]
        nodes.append(start_node('alignment_node', 'alignment_node',
                                ['--params-file', str(PARAMS),
                                 *[a for p in reliable_inputs for a in ('-p', p)]],
                                env, tmp_path / 'logs'))
        deadline = time.monotonic() + RUN_DEADLINE_S
        replay_log_path = tmp_path / 'logs' / 'bag_replay.log'

        def spin_until(done: Any, what: str) -> None:
            while not done():
                executor.spin_once(timeout_sec=0.05)
                dead = [n.label for n in nodes if n.process.poll() is not None]
                if dead or time.monotonic() > deadline:
                    logs = {n.label: n.log_text()[-3000:] for n in nodes}
                    replay_log = replay_log_path.read_text() if replay is not None else ''
                    raise AssertionError(
                        f'waiting for {what}: exited {dead}; updates received '
                        f'{len(misalignment)}/{len(ellipsoid)} of {len(history)}, attitudes '
                        f'{len(attitude)}/{len(covariance)} of {len(attitude_rows)}; logs {logs}; '
                        f'bag_replay: {replay_log[-2000:]}')

        spin_until(lambda: all(s.get_publisher_count() >= 1 for s in subs) and all(
            collector.get_subscriptions_info_by_topic(t) for t in TRACKER_TOPICS),
            'the alignment node to publish its outputs and subscribe to the trackers')
        for topic in TRACKER_TOPICS:  # the override took effect: reliable inputs
            (info,) = collector.get_subscriptions_info_by_topic(topic)  # the node's only
            assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE, topic
        with open(replay_log_path, 'wb') as log:
            replay = subprocess.Popen(
                [*node_command('bag_replay'), str(bag), '--rate', str(REPLAY_RATE),
                 '--wait-for-subscribers', '1', '--wait-timeout-s', '30'],
                env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            spin_until(lambda: replay.poll() is not None, 'bag_replay to finish')
            assert replay.returncode == 0, replay_log_path.read_text()
            spin_until(lambda: min(len(misalignment), len(relative), len(ellipsoid))
                       >= len(history) and min(len(attitude), len(covariance))
                       >= len(attitude_rows), 'every update and fused attitude of the replay')
        codes = stop_nodes(nodes)
        for _ in range(10):  # anything still in flight (there must be nothing more)
            executor.spin_once(timeout_sec=0.02)
        executor.shutdown()
        collector.destroy_node()
    finally:
        if replay is not None and replay.poll() is None:
            replay.kill()
            replay.wait()
        if not codes and nodes:
            stop_nodes(nodes)
        rclpy.try_shutdown(context=context)
    replay_text = replay_log_path.read_text()
    assert f'done: published {n_messages} of {n_messages} messages' in replay_text, replay_text
    assert codes == {'alignment_node': 0}, nodes[0].log_text()

    # no message lost, none extra: one output per offline update
    seqs = sorted(misalignment)
    assert len(seqs) == len(history), (len(seqs), len(history))
    assert sorted(ellipsoid) == sorted(relative) == seqs
    # the final estimate, against the offline JSON, exactly
    last = seqs[-1]
    stamp_ns, q_err = quaternion_stamped_to_numpy(misalignment[last], expected_frame_id='st1')
    assert stamp_ns == offline['stamp_ns']
    assert q_err.tolist() == offline['misalignment_xyzw']
    assert list(ellipsoid[last].data) == [v for row in offline['ellipsoid_rad2'] for v in row]
    assert ellipsoid_to_numpy(ellipsoid[last]).tolist() == offline['ellipsoid_rad2']
    _, q_rel = quaternion_stamped_to_numpy(relative[last], expected_frame_id='st1')
    assert q_rel.tolist() == offline['relative_attitude_xyzw']
    # and every update on the way, in order
    for seq, upd in zip(seqs, history, strict=True):
        stamp_ns, q_err = quaternion_stamped_to_numpy(misalignment[seq])
        assert (stamp_ns, q_err.tolist(), list(ellipsoid[seq].data)) == \
               (upd.stamp_ns, upd.misalignment_xyzw.tolist(),
                upd.ellipsoid_rad2.ravel().tolist()), f'update {seq}'
    # every fused attitude, in order: the --attitude rows and the offline matrices, exactly
    att_seqs = sorted(attitude)
    assert len(att_seqs) == len(attitude_rows), (len(att_seqs), len(attitude_rows))
    assert sorted(covariance) == att_seqs
    for seq, row, fused in zip(att_seqs, attitude_rows, offline_run.attitudes, strict=True):
        stamp_ns, q = quaternion_stamped_to_numpy(attitude[seq], expected_frame_id='icrf')
        c = list(covariance[seq].data)
        assert [stamp_ns, *q.tolist(), c[0], c[1], c[2], c[4], c[5], c[8]] == \
               [int(row[0]), *map(float, row[1:])], f'fused attitude {seq}'
        assert c == fused.covariance_rad2.ravel().tolist(), f'fused attitude {seq}'


def test_bench_bags_small_run_checks_its_own_equivalences(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``startracker-align bench --bags`` on a small bag: every row, and its own checks (the
    built-in reader and rclpy give the same estimate; the staged engine pass ends where the
    end-to-end run does) pass."""
    from startracker_align.benchmarks import throughput as bench_bags

    assert bench_bags.main(['--exposures', '20', '--out', str(tmp_path), '--no-pin',
                            '--profile-top', '5']) == 0
    text = capsys.readouterr().out
    results = json.loads((tmp_path / 'bench_bags.json').read_text())
    assert [(r['pairing'], r['estimator'], r['decoder']) for r in results['process']] == \
        list(bench_bags.PROCESS_RUNS)
    assert all(r['frames'] == 20 and r['exposures_per_s'] > 0 for r in results['process'])
    assert [r['storage'] for r in results['simulate']] == ['mcap', 'sqlite3']
    assert results['decoders_identical'] is True
    assert [s['engine_matches_process'] for s in results['stages']] == [True, True]
    assert len(results['profile_top']) == 5
    assert 'guaranteed_step (hot loop, floats)' in results['scalar_update_us']
    assert 'FAIL  ' not in text and text.count('PASS  ') == 3
    assert '| process | all | hybrid | builtin |' in text
    assert 'tottime' in (tmp_path / 'bench_bags_profile.txt').read_text()
