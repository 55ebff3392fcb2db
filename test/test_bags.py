"""Tests of startracker_align.bags: Jazzy rosbag2 write/read without DDS."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip('rclpy')
pytest.importorskip('rosbags')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from startracker_align.bags import (  # noqa: E402
    ATTITUDE_MSGTYPE,
    JAZZY_METADATA_VERSION,
    STARS_MSGTYPE,
    BagError,
    BagWriter,
    deserialize,
    discover_trackers,
    jazzy_typestore,
    open_bag,
    qos_to_rosbags,
    serialize,
    type_description_hash,
)

ELLIPSOID_MSGTYPE = 'std_msgs/msg/Float64MultiArray'
DIAG_MSGTYPE = 'diagnostic_msgs/msg/DiagnosticArray'
SUFFIX = {'mcap': '.mcap', 'sqlite3': '.db3'}


# ------------------------------------------------------------------------------------------
# message builders (independent of msg_adapters: the bag layer must not depend on them)
# ------------------------------------------------------------------------------------------


def attitude_msg(stamp_ns: int, q_xyzw: np.ndarray) -> QuaternionStamped:
    m = QuaternionStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    m.header.frame_id = 'icrf'
    m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w = (float(v) for v in q_xyzw)
    return m


def stars_msg(stamp_ns: int, name: str, rng: np.random.Generator, m: int) -> PointCloud2:
    """A contract-layout cloud (point_step 56) with ``m`` random unit vectors."""
    dtype = np.dtype(
        {
            'names': ['x', 'y', 'z', 'cat_x', 'cat_y', 'cat_z', 'star_id', 'magnitude'],
            'formats': ['<f8'] * 6 + ['<u4', '<f4'],
            'offsets': [0, 8, 16, 24, 32, 40, 48, 52],
            'itemsize': 56,
        }
    )
    v = rng.normal(size=(m, 6))
    v[:, :3] /= np.linalg.norm(v[:, :3], axis=1, keepdims=True)
    v[:, 3:] /= np.linalg.norm(v[:, 3:], axis=1, keepdims=True)
    pts = np.zeros(m, dtype)
    for i, key in enumerate(dtype.names[:6]):
        pts[key] = v[:, i]
    pts['star_id'] = np.arange(1, m + 1)
    pts['magnitude'] = rng.uniform(1, 6, m)
    msg = PointCloud2()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.header.frame_id = name
    msg.height, msg.width = 1, m
    types = [PointField.FLOAT64] * 6 + [PointField.UINT32, PointField.FLOAT32]
    msg.fields = [
        PointField(name=n, offset=dtype.fields[n][1], datatype=t, count=1)
        for n, t in zip(dtype.names, types)
    ]
    msg.is_bigendian, msg.point_step, msg.row_step = False, 56, 56 * m
    msg.data = pts.tobytes()
    msg.is_dense = True
    return msg


def ellipsoid_msg() -> Float64MultiArray:
    m = Float64MultiArray()
    m.layout.dim = [
        MultiArrayDimension(label='rows', size=3, stride=9),
        MultiArrayDimension(label='cols', size=3, stride=3),
    ]
    m.data = (np.eye(3) * 1e-9).ravel().tolist()
    return m


def diag_msg(stamp_ns: int) -> DiagnosticArray:
    d = DiagnosticArray()
    d.header.stamp.sec, d.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    d.status = [
        DiagnosticStatus(
            level=DiagnosticStatus.OK,
            name='alignment: st1-st2',
            message='converging',
            hardware_id='st2',
            values=[KeyValue(key='frames', value='3')],
        )
    ]
    return d


def scenario_messages(n_exposures: int = 6, seed: int = 7) -> list[tuple[str, str, object, int]]:
    """(topic, msgtype, rclpy msg, log_time_ns) for two trackers plus alignment outputs."""
    rng = np.random.default_rng(seed)
    out: list[tuple[str, str, object, int]] = []
    t0 = 1_700_000_000 * 10**9
    for k in range(n_exposures):
        stamp = t0 + k * 250_000_000
        for name in ('st1', 'st2'):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            out.append((f'/{name}/attitude', ATTITUDE_MSGTYPE, attitude_msg(stamp, q), stamp))
            out.append((f'/{name}/stars', STARS_MSGTYPE, stars_msg(stamp, name, rng, 5), stamp))
        out.append(('/alignment/st2/ellipsoid', ELLIPSOID_MSGTYPE, ellipsoid_msg(), stamp + 1))
        out.append(('/diagnostics', DIAG_MSGTYPE, diag_msg(stamp), stamp + 2))
    return out


def write_bag(path: Path, storage: str, items, **kw) -> list[tuple[str, bytes, int]]:
    written: list[tuple[str, bytes, int]] = []
    with BagWriter(path, storage, **kw) as w:
        for topic, msgtype, msg, t in items:
            if not w.has_topic(topic):
                w.add_topic(topic, msgtype, [QoSProfile(depth=10)])
            data = msg if isinstance(msg, bytes) else serialize(msg)
            w.write(topic, data, t)
            written.append((topic, data, t))
    return written


# ------------------------------------------------------------------------------------------
# round trip
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip_exact_bytes_and_log_times(tmp_path: Path, storage: str) -> None:
    items = scenario_messages()
    # write in a scrambled order: the reader must return log-time order
    rng = np.random.default_rng(1)
    scrambled = [items[i] for i in rng.permutation(len(items))]
    written = write_bag(tmp_path / 'bag', storage, scrambled)

    with open_bag(tmp_path / 'bag') as bag:
        assert bag.storage == storage
        assert bag.message_count == len(items)
        assert bag.topics == {t: m for t, m, _, _ in items}
        got = [(m.topic, m.cdr_bytes, m.log_time_ns) for m in bag.messages()]
        msgtypes = {m.topic: m.msgtype for m in bag.messages()}
    expected = sorted(written, key=lambda x: x[2])
    assert [g[2] for g in got] == [e[2] for e in expected]
    assert sorted(got) == sorted(written)  # every message, exact bytes, exact log time
    assert msgtypes == {t: m for t, m, _, _ in items}
    # the bytes decode to the very messages that were serialized
    by_key = {(t, data): (mt, msg) for (t, mt, msg, _), (_, data, _) in zip(scrambled, written)}
    for topic, data, _ in got:
        msgtype, msg = by_key[(topic, data)]
        assert deserialize(msgtype, data) == msg


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_topic_selection(tmp_path: Path, storage: str) -> None:
    items = scenario_messages(3)
    write_bag(tmp_path / 'bag', storage, items)
    with open_bag(tmp_path / 'bag') as bag:
        got = [m.topic for m in bag.messages(['/st2/stars'])]
        assert got == ['/st2/stars'] * 3
        with pytest.raises(BagError, match='not in the bag: /nope'):
            list(bag.messages(['/nope']))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_split_by_size_and_duration(tmp_path: Path, storage: str) -> None:
    items = scenario_messages(8)
    sizes = [len(serialize(m)) for _, _, m, _ in items]
    limit = 3 * max(sizes)
    written = write_bag(tmp_path / 'size', storage, items, split_size_bytes=limit)
    meta = yaml.safe_load((tmp_path / 'size' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    files = info['relative_file_paths']
    assert len(files) > 2
    assert files == [f'size_{i}{SUFFIX[storage]}' for i in range(len(files))]
    assert sorted(p.name for p in (tmp_path / 'size').iterdir()) == sorted(
        files + ['metadata.yaml']
    )
    assert sum(f['message_count'] for f in info['files']) == info['message_count'] == len(items)
    with open_bag(tmp_path / 'size') as bag:
        got = [(m.topic, m.cdr_bytes, m.log_time_ns) for m in bag.messages()]
    assert sorted(got) == sorted(written)
    assert [g[2] for g in got] == sorted(w[2] for w in written)
    # each file stays within the limit and is itself a readable storage file
    for name in files:
        with open_bag(tmp_path / 'size' / name) as part:
            assert sum(len(m.cdr_bytes) for m in part.messages()) <= limit

    write_bag(tmp_path / 'dur', storage, items, split_duration_s=0.5)
    info = yaml.safe_load((tmp_path / 'dur' / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information'
    ]
    # 8 exposures 0.25 s apart: a new file every 0.5 s of log time -> 4 files
    assert len(info['files']) == 4
    assert all(f['duration']['nanoseconds'] < 500_000_000 for f in info['files'])


def test_mcap_bag_decodes_with_independent_mcap_reader(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    items = scenario_messages(4)
    write_bag(tmp_path / 'bag', 'mcap', items)
    expected = {(t, int(tt)): msg for t, _, msg, tt in items}
    decoded = 0
    with open(tmp_path / 'bag' / 'bag_0.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        for schema, channel, message, ros_msg in reader.iter_decoded_messages():
            assert channel.message_encoding == 'cdr'
            assert schema.encoding == 'ros2msg'
            orig = expected[(channel.topic, message.log_time)]
            assert schema.name == type(orig).__module__.split('.')[0] + '/msg/' + type(
                orig
            ).__name__
            if hasattr(orig, 'header'):
                assert ros_msg.header.stamp.sec == orig.header.stamp.sec
                assert ros_msg.header.stamp.nanosec == orig.header.stamp.nanosec
                assert ros_msg.header.frame_id == orig.header.frame_id
            if isinstance(orig, QuaternionStamped):
                assert ros_msg.quaternion.w == orig.quaternion.w
            elif isinstance(orig, PointCloud2):
                assert bytes(ros_msg.data) == bytes(orig.data)
                assert [fl.name for fl in ros_msg.fields] == [fl.name for fl in orig.fields]
            elif isinstance(orig, Float64MultiArray):
                assert list(ros_msg.data) == list(orig.data)
            elif isinstance(orig, DiagnosticArray):
                assert ros_msg.status[0].values[0].value == '3'
            decoded += 1
    assert decoded == len(items)


# ------------------------------------------------------------------------------------------
# metadata as Jazzy writes it
# ------------------------------------------------------------------------------------------


def _installed_type_hash(msgtype: str) -> str | None:
    pkg, _, name = msgtype.split('/')
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        path = Path(prefix) / 'share' / pkg / 'msg' / f'{name}.json'
        if path.is_file():
            hashes = json.loads(path.read_text())['type_hashes']
            return next(h['hash_string'] for h in hashes if h['type_name'] == msgtype)
    return None


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_metadata_is_jazzy_v9(tmp_path: Path, storage: str) -> None:
    items = scenario_messages(2)
    with BagWriter(tmp_path / 'bag', storage, ros_distro='jazzy') as w:
        w.add_topic(
            '/st1/attitude', ATTITUDE_MSGTYPE, [QoSProfile(depth=10), qos_profile_sensor_data]
        )
        for topic, msgtype, msg, t in items:
            if topic == '/st1/attitude':
                w.write(topic, serialize(msg), t)
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information'
    ]
    assert JAZZY_METADATA_VERSION == 9
    assert info['version'] == 9
    assert info['storage_identifier'] == storage
    assert info['ros_distro'] == 'jazzy'
    assert info['compression_mode'] == '' and info['compression_format'] == ''
    assert info['relative_file_paths'] == [f'bag_0{SUFFIX[storage]}']
    assert info['message_count'] == 2
    assert info['duration']['nanoseconds'] == 250_000_000
    assert info['starting_time']['nanoseconds_since_epoch'] == items[0][3]
    (topic,) = info['topics_with_message_count']
    assert topic['message_count'] == 2
    tm = topic['topic_metadata']
    assert (tm['name'], tm['type'], tm['serialization_format']) == (
        '/st1/attitude',
        ATTITUDE_MSGTYPE,
        'cdr',
    )
    # v9: a YAML list of profiles with lower-case policy names
    qos = tm['offered_qos_profiles']
    assert isinstance(qos, list) and len(qos) == 2
    assert qos[0]['history'] == 'keep_last' and qos[0]['depth'] == 10
    assert qos[0]['reliability'] == 'reliable' and qos[1]['reliability'] == 'best_effort'
    assert qos[0]['durability'] == 'volatile'
    assert set(qos[0]['deadline']) == {'sec', 'nsec'}
    installed = _installed_type_hash(ATTITUDE_MSGTYPE)
    assert tm['type_description_hash'] == type_description_hash(ATTITUDE_MSGTYPE)
    if installed is not None:
        assert tm['type_description_hash'] == installed
    with open_bag(tmp_path / 'bag') as bag:
        assert bag.metadata_version == 9
        assert bag.ros_distro == 'jazzy'
        (q0, q1) = bag.offered_qos('/st1/attitude')
        assert q0.depth == 10 and q1.reliability.name == 'BEST_EFFORT'
        assert bag.type_hash('/st1/attitude') == tm['type_description_hash']


def test_mcap_channel_metadata_holds_qos_as_yaml_string(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    with BagWriter(tmp_path / 'bag') as w:
        w.add_topic('/st1/stars', STARS_MSGTYPE, [qos_profile_sensor_data])
        w.write('/st1/stars', serialize(stars_msg(5, 'st1', np.random.default_rng(0), 3)), 5)
    with open(tmp_path / 'bag' / 'bag_0.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    (channel,) = summary.channels.values()
    text = channel.metadata['offered_qos_profiles']
    assert isinstance(text, str)
    (profile,) = yaml.safe_load(text)
    assert profile['reliability'] == 'best_effort' and profile['depth'] == 5


def test_qos_conversion() -> None:
    p = QoSProfile(depth=3, reliability=ReliabilityPolicy.BEST_EFFORT)
    p.deadline = Duration(seconds=1, nanoseconds=500_000_000)
    q = qos_to_rosbags(p)
    assert q.depth == 3 and q.reliability.name == 'BEST_EFFORT'
    assert (q.deadline.sec, q.deadline.nsec) == (1, 500_000_000)
    # rmw's "infinite" duration survives as rosbag2 writes it
    p.lifespan = Duration(nanoseconds=2**63 - 1)
    assert tuple(qos_to_rosbags(p).lifespan) == (9223372036, 854775807)
    m = qos_to_rosbags({'history': 'keep_all', 'depth': 0, 'reliability': 1, 'durability': 2})
    assert m.history.name == 'KEEP_ALL' and m.reliability.name == 'RELIABLE'
    with pytest.raises(BagError, match="unknown QoS reliability 'sometimes'"):
        qos_to_rosbags({'reliability': 'sometimes'})
    with pytest.raises(BagError, match='cannot use int as a QoS profile'):
        qos_to_rosbags(5)


# ------------------------------------------------------------------------------------------
# writer contract
# ------------------------------------------------------------------------------------------


def test_metadata_written_when_the_with_block_raises(tmp_path: Path) -> None:
    msg = serialize(attitude_msg(10, np.array([0.0, 0.0, 0.0, 1.0])))
    with pytest.raises(RuntimeError, match='boom'):
        with BagWriter(tmp_path / 'bag') as w:
            w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE)
            w.write('/st1/attitude', msg, 10)
            w.write('/st1/attitude', msg, 20)
            raise RuntimeError('boom')
    assert (tmp_path / 'bag' / 'metadata.yaml').is_file()
    with open_bag(tmp_path / 'bag') as bag:
        assert [m.log_time_ns for m in bag.messages()] == [10, 20]


def test_offered_qos_of_late_publishers_reach_metadata(tmp_path: Path) -> None:
    msg = serialize(attitude_msg(10, np.array([0.0, 0.0, 0.0, 1.0])))
    with BagWriter(tmp_path / 'bag') as w:
        w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE, [QoSProfile(depth=10)])
        w.write('/st1/attitude', msg, 10)
        w.set_offered_qos('/st1/attitude', w.offered_qos('/st1/attitude') + [
            qos_profile_sensor_data])
        with pytest.raises(BagError, match='was not added'):
            w.set_offered_qos('/nope', [])
    with open_bag(tmp_path / 'bag') as bag:
        profiles = bag.offered_qos('/st1/attitude')
    assert [q.reliability.name for q in profiles] == ['RELIABLE', 'BEST_EFFORT']


def test_writer_rejects_bad_use(tmp_path: Path) -> None:
    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError, match='exists already'):
        BagWriter(tmp_path / 'exists')
    with pytest.raises(BagError, match="unknown storage 'zip'"):
        BagWriter(tmp_path / 'b', 'zip')  # type: ignore[arg-type]
    with pytest.raises(BagError, match='split_size_bytes must be > 0'):
        BagWriter(tmp_path / 'b', split_size_bytes=0)
    w = BagWriter(tmp_path / 'b')
    with pytest.raises(BagError, match='not open'):
        w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE)
    with w:
        with pytest.raises(BagError, match='was not added'):
            w.write('/st1/attitude', b'\x00\x01\x00\x00', 0)
        with pytest.raises(BagError, match='must be absolute'):
            w.add_topic('st1/attitude', ATTITUDE_MSGTYPE)
        with pytest.raises(BagError, match="unknown message type 'my_msgs/msg/Nope'"):
            w.add_topic('/x', 'my_msgs/msg/Nope')
        with pytest.raises(BagError, match='type hash RIHS01_00 .* differs'):
            w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE, type_hash='RIHS01_00')
        w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE)
        with pytest.raises(BagError, match='already registered with type'):
            w.add_topic('/st1/attitude', STARS_MSGTYPE)
        with pytest.raises(BagError, match='must be bytes, got str'):
            w.write('/st1/attitude', 'abc', 0)  # type: ignore[arg-type]
        with pytest.raises(BagError, match=r'log_time_ns must be in \[0, 2\^63\)'):
            w.write('/st1/attitude', b'\x00\x01\x00\x00', -1)
    with pytest.raises(BagError, match='is closed'):
        w.write('/st1/attitude', b'\x00\x01\x00\x00', 0)


# ------------------------------------------------------------------------------------------
# reader errors: one BagError, one line
# ------------------------------------------------------------------------------------------


def _small_bag(path: Path, storage: str = 'mcap', n: int = 50) -> Path:
    items = [
        ('/st1/attitude', ATTITUDE_MSGTYPE, attitude_msg(k, np.array([0, 0, 0, 1.0])), k)
        for k in range(n)
    ]
    with BagWriter(path, storage) as w:
        w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE)
        for topic, _, msg, t in items:
            w.write(topic, serialize(msg), t)
    return path


def _read_all(path: Path) -> int:
    with open_bag(path) as bag:
        return sum(1 for _ in bag.messages())


def _truncate(bag: Path, storage: str) -> None:
    f = bag / f'{bag.name}_0{SUFFIX[storage]}'
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])


def _scribble(bag: Path, storage: str) -> None:
    f = bag / f'{bag.name}_0{SUFFIX[storage]}'
    data = bytearray(f.read_bytes())
    data[64:-64] = bytes([0xAB]) * (len(data) - 128)
    f.write_bytes(bytes(data))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
@pytest.mark.parametrize(
    ('damage', 'match'),
    [
        (_truncate, 'cannot read bag'),
        (_scribble, 'cannot read bag'),
    ],
    ids=['truncated', 'corrupt'],
)
def test_damaged_storage_raises_bag_error(tmp_path: Path, storage: str, damage, match) -> None:
    bag = _small_bag(tmp_path / 'bag', storage)
    damage(bag, storage)
    with pytest.raises(BagError, match=match) as info:
        _read_all(bag)
    assert '\n' not in str(info.value)


def test_reader_errors(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='bag not found'):
        open_bag(tmp_path / 'missing')
    (tmp_path / 'plain_dir').mkdir()
    with pytest.raises(BagError, match='not a rosbag2 bag: .* has no metadata.yaml'):
        open_bag(tmp_path / 'plain_dir')
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagError, match='not a rosbag2 bag'):
        open_bag(tmp_path / 'notes.txt')
    (tmp_path / 'garbage.mcap').write_bytes(os.urandom(200))
    with pytest.raises(BagError, match='cannot read bag'):
        open_bag(tmp_path / 'garbage.mcap')

    empty = tmp_path / 'empty'
    with BagWriter(empty) as w:
        w.add_topic('/st1/attitude', ATTITUDE_MSGTYPE)
    with pytest.raises(BagError, match='is empty'):
        open_bag(empty)
    with open_bag(empty, allow_empty=True) as bag:
        assert bag.message_count == 0 and list(bag.messages()) == []

    bag = _small_bag(tmp_path / 'unknown_storage')
    meta = bag / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('identifier: mcap', 'identifier: zip'))
    with pytest.raises(BagError, match="unknown storage 'zip'"):
        open_bag(bag)

    bag = _small_bag(tmp_path / 'bad_yaml')
    (bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed\n')
    with pytest.raises(BagError, match='corrupt bag metadata') as info:
        open_bag(bag)
    assert '\n' not in str(info.value)

    bag = _small_bag(tmp_path / 'missing_file')
    (bag / 'missing_file_0.mcap').unlink()
    with pytest.raises(BagError, match='database files are missing'):
        open_bag(bag)

    # metadata promising more messages than the storage holds = truncated bag
    bag = _small_bag(tmp_path / 'short', n=50)
    meta = bag / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('message_count: 50', 'message_count: 80'))
    with pytest.raises(BagError, match='truncated bag .* read 50 of 80'):
        _read_all(bag)


# ------------------------------------------------------------------------------------------
# serializer compatibility: rosbags typestore vs rclpy
# ------------------------------------------------------------------------------------------


def _rosbags_quaternion_stamped(store, stamp_ns: int, q) -> object:
    Time = store.types['builtin_interfaces/msg/Time']
    Header = store.types['std_msgs/msg/Header']
    Quaternion = store.types['geometry_msgs/msg/Quaternion']
    QS = store.types[ATTITUDE_MSGTYPE]
    sec, nsec = divmod(stamp_ns, 10**9)
    return QS(Header(Time(sec, nsec), 'icrf'), Quaternion(*[float(v) for v in q]))


def _rosbags_pointcloud(store, ros_msg: PointCloud2) -> object:
    Time = store.types['builtin_interfaces/msg/Time']
    Header = store.types['std_msgs/msg/Header']
    PF = store.types['sensor_msgs/msg/PointField']
    PC2 = store.types[STARS_MSGTYPE]
    h = ros_msg.header
    return PC2(
        Header(Time(h.stamp.sec, h.stamp.nanosec), h.frame_id),
        ros_msg.height,
        ros_msg.width,
        [PF(f.name, f.offset, f.datatype, f.count) for f in ros_msg.fields],
        ros_msg.is_bigendian,
        ros_msg.point_step,
        ros_msg.row_step,
        np.frombuffer(bytes(ros_msg.data), np.uint8),
        ros_msg.is_dense,
    )


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_serialized_by_rosbags_reads_identically(tmp_path: Path, storage: str) -> None:
    store = jazzy_typestore()
    rng = np.random.default_rng(3)
    ros_items = []
    rb_items = []
    for k in range(5):
        stamp = 10**9 * (k + 1) + 123
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        att = attitude_msg(stamp, q)
        cloud = stars_msg(stamp, 'st1', rng, 4)
        ros_items += [('/st1/attitude', ATTITUDE_MSGTYPE, att, stamp)]
        ros_items += [('/st1/stars', STARS_MSGTYPE, cloud, stamp)]
        rb_q = _rosbags_quaternion_stamped(store, stamp, q)
        rb_att = bytes(store.serialize_cdr(rb_q, ATTITUDE_MSGTYPE))
        rb_cloud = bytes(store.serialize_cdr(_rosbags_pointcloud(store, cloud), STARS_MSGTYPE))
        rb_items += [('/st1/attitude', ATTITUDE_MSGTYPE, rb_att, stamp)]
        rb_items += [('/st1/stars', STARS_MSGTYPE, rb_cloud, stamp)]
    write_bag(tmp_path / 'rclpy', storage, ros_items)
    write_bag(tmp_path / 'rosbags', storage, rb_items)
    with open_bag(tmp_path / 'rclpy') as a, open_bag(tmp_path / 'rosbags') as b:
        for ma, mb in zip(a.messages(), b.messages(), strict=True):
            assert (ma.topic, ma.msgtype, ma.log_time_ns) == (mb.topic, mb.msgtype, mb.log_time_ns)
            for decoder in ('rclpy', 'rosbags'):
                da = deserialize(ma.msgtype, ma.cdr_bytes, decoder)
                db = deserialize(mb.msgtype, mb.cdr_bytes, decoder)
                assert da == db
            assert deserialize(ma.msgtype, ma.cdr_bytes, 'rosbags') == deserialize_message(
                ma.cdr_bytes, type(da)
            )


def test_rosbags_decoder_matches_rclpy_for_every_output_type() -> None:
    for topic, msgtype, msg, _ in scenario_messages(1):
        data = serialize(msg)
        assert deserialize(msgtype, data, 'rosbags') == deserialize(msgtype, data, 'rclpy') == msg


def test_deserialize_errors() -> None:
    with pytest.raises(BagError, match='cannot decode a geometry_msgs/msg/QuaternionStamped'):
        deserialize(ATTITUDE_MSGTYPE, b'\x00\x01\x00\x00\x01', 'rclpy')
    with pytest.raises(BagError, match='cannot decode a geometry_msgs/msg/QuaternionStamped'):
        deserialize(ATTITUDE_MSGTYPE, b'\x00\x01\x00\x00\x01', 'rosbags')
    with pytest.raises(BagError, match="malformed message type 'QuaternionStamped'"):
        deserialize('QuaternionStamped', b'')
    with pytest.raises(BagError, match="unknown decoder 'fast'"):
        deserialize(ATTITUDE_MSGTYPE, b'', 'fast')  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------
# tracker discovery
# ------------------------------------------------------------------------------------------


def test_discover_trackers_by_name_and_type() -> None:
    topics = {
        '/st1/attitude': ATTITUDE_MSGTYPE,
        '/st1/stars': STARS_MSGTYPE,
        '/st2/attitude': ATTITUDE_MSGTYPE,
        '/st2/stars': STARS_MSGTYPE,
        '/st3/attitude': ATTITUDE_MSGTYPE,  # no stars: not a tracker
        '/st4/attitude': STARS_MSGTYPE,  # wrong type
        '/st4/stars': STARS_MSGTYPE,
        '/alignment/st2/misalignment': ATTITUDE_MSGTYPE,
        '/diagnostics': DIAG_MSGTYPE,
    }
    found = discover_trackers(topics)
    assert list(found) == ['st1', 'st2']
    assert found['st2'].attitude_topic == '/st2/attitude'
    assert found['st2'].stars_topic == '/st2/stars'
    # the graph API form: [(name, [types])]
    assert discover_trackers([(t, [m]) for t, m in topics.items()]) == found
    assert discover_trackers(topics, required=['st1', 'st2']) == found
    with pytest.raises(BagError, match=r'missing topic /st3/stars \(sensor_msgs/msg/PointCl'):
        discover_trackers(topics, required=['st3'])
    with pytest.raises(
        BagError,
        match='topic /st4/attitude has type sensor_msgs/msg/PointCloud2, expected geometry_msgs',
    ):
        discover_trackers(topics, required=['st4'])
    with pytest.raises(BagError, match='missing topic /st9/attitude'):
        discover_trackers(topics, required=['st9'])
