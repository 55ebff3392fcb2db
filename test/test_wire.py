"""One-step readers of serialized tracker messages (``msg_adapters.wire``) against the
per-message adapters on the deserialized message, and :meth:`EngineFeed.attitude_cdr` /
:meth:`~EngineFeed.stars_cdr` / :meth:`~EngineFeed.many_cdr` against :meth:`EngineFeed.attitude`
/ :meth:`~EngineFeed.stars` of the deserialized messages.

The rule under test: a wire reader returns either exactly the values the per-message adapter
returns for ``deserialize_message(raw)`` (bit for bit) or ``None``; it never raises, and it
returns values only for bytes rclpy deserializes into a message the adapter accepts.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

pytest.importorskip('rclpy')
# the per-message adapter's np.linalg.norm of a 1e300 component warns (it then refuses it)
pytestmark = pytest.mark.filterwarnings('ignore:overflow encountered:RuntimeWarning')

from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from msg_adapters import (  # noqa: E402
    AdapterError,
    StarArrays,
    numpy_to_quaternion_stamped,
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    star_cloud_stamp_ns,
    stars_to_pointcloud2,
)
from msg_adapters._common import CONTRACT_UNIT_TOLERANCE  # noqa: E402
from msg_adapters.wire import (  # noqa: E402
    quaternion_stamped_batch_cdr,
    quaternion_stamped_from_cdr,
    read_pointcloud2,
    stars_batch_cdr,
    stars_from_cdr,
)
from startracker_align.bags import (  # noqa: E402
    ATTITUDE_MSGTYPE,
    STARS_MSGTYPE,
    BagError,
    decode_tracker_message,
    open_bag,
)
from startracker_align.core.engine import AlignmentEngine  # noqa: E402
from startracker_align.feed import EngineFeed  # noqa: E402
# the paper bag of 60 exposures and the node's configuration, the refusal and update keys
import test_batch_decoding  # noqa: E402
from test_batch_decoding import EXPOSURES, _refusal, _update_key  # noqa: E402

TOL = CONTRACT_UNIT_TOLERANCE
MAX_POINTS = 100
#: Inside the tolerance by far more than NORM_MARGIN (1e-12): such values must be read.
INSIDE = 0.9 * TOL
MSG_CLASS = {'attitude': QuaternionStamped, 'stars': PointCloud2}
MSGTYPE = {'attitude': ATTITUDE_MSGTYPE, 'stars': STARS_MSGTYPE}
F64, U32, F32 = PointField.FLOAT64, PointField.UINT32, PointField.FLOAT32


# -- reference: rclpy + the per-message adapter ------------------------------------------------
def adapter_attitude(raw, frame='icrf'):
    """``quaternion_stamped_to_numpy`` of the rclpy-deserialized bytes; ``'undecodable'`` or
    ``'refused'`` where there is no value."""
    try:
        msg = deserialize_message(bytes(raw), QuaternionStamped)
    except Exception:  # noqa: BLE001 - rclpy's C deserializer raises several types
        return 'undecodable'
    try:
        return quaternion_stamped_to_numpy(msg, expected_frame_id=frame)
    except AdapterError:
        return 'refused'


def adapter_stars(raw, frame, max_points=MAX_POINTS):
    """``(star_cloud_stamp_ns, pointcloud2_to_stars)`` of the rclpy-deserialized bytes, or
    ``'undecodable'`` / ``'refused'``."""
    try:
        msg = deserialize_message(bytes(raw), PointCloud2)
    except Exception:  # noqa: BLE001
        return 'undecodable'
    try:
        stars = pointcloud2_to_stars(msg, expected_frame_id=frame, max_points=max_points)
        return star_cloud_stamp_ns(msg), stars
    except AdapterError:
        return 'refused'


def same_attitude(value, ref):
    return (value[0] == ref[0] and type(value[0]) is int and value[1].dtype == ref[1].dtype
            and value[1].shape == ref[1].shape and value[1].tobytes() == ref[1].tobytes())


def same_stars(value, ref):
    if value[0] != ref[0] or type(value[0]) is not int:
        return False
    for name in ('measured_unit', 'catalog_unit', 'star_id', 'magnitude'):
        a, b = getattr(value[1], name), getattr(ref[1], name)
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            return False
    return value[1].measured_unit.flags.c_contiguous and value[1].catalog_unit.flags.c_contiguous


def assert_attitude_rule(raw, value, frame='icrf'):
    """``value`` (a wire reader's) is None or exactly the adapter's values."""
    if value is None:
        return
    ref = adapter_attitude(raw, frame)
    assert not isinstance(ref, str), f'wire read values the fallback path {ref}'
    assert same_attitude(value, ref)


def assert_stars_rule(raw, value, frame, max_points=MAX_POINTS):
    if value is None:
        return
    ref = adapter_stars(raw, frame, max_points)
    assert not isinstance(ref, str), f'wire read values the fallback path {ref}'
    assert same_stars(value, ref)


# -- (a) random valid messages ---------------------------------------------------------------
FRAMES = st.sampled_from(['icrf', 'st1', 'st2', '', 'a', 'x' * 37, 'ünï-cödé', 'trk 9'])
STAMPS = st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 10**9 - 1))


@st.composite
def unit_rows(draw, m):
    """``(m, 3)`` unit vectors off unit norm by less than INSIDE."""
    raw = np.array(draw(st.lists(st.tuples(*[st.floats(-1, 1)] * 3), min_size=m, max_size=m)),
                   dtype=np.float64).reshape(m, 3)
    raw[np.linalg.norm(raw, axis=1) < 1e-3] = (0.0, 0.0, 1.0)
    v = raw / np.linalg.norm(raw, axis=1)[:, None]
    scale = draw(st.lists(st.floats(-INSIDE, INSIDE), min_size=m, max_size=m))
    return v * (1.0 + np.array(scale))[:, None]


@st.composite
def quaternion_messages(draw):
    stamp = draw(STAMPS)
    frame = draw(FRAMES)
    q = draw(unit_rows(1))[0]
    w = draw(st.floats(-1, 1))
    quat = np.append(q * math.sqrt(max(0.0, 1 - w * w)), w)
    quat *= 1.0 + draw(st.floats(-INSIDE / 2, INSIDE / 2)) / max(np.linalg.norm(quat), 1e-300)
    msg = QuaternionStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = frame
    msg.quaternion.x, msg.quaternion.y, msg.quaternion.z, msg.quaternion.w = map(float, quat)
    return frame, serialize_message(msg)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(quaternion_messages())
def test_random_valid_attitudes_are_read_with_the_adapters_values(case):
    frame, raw = case
    ref = adapter_attitude(raw, frame)
    if isinstance(ref, str):  # the drawn norm fell outside the tolerance: not a valid message
        assert quaternion_stamped_from_cdr(raw, frame) is None
        return
    for expected in (frame, None):
        value = quaternion_stamped_from_cdr(raw, expected)
        assert value is not None
        assert same_attitude(value, ref)
    assert quaternion_stamped_from_cdr(raw, frame + 'x') is None  # another frame: not proven
    (batch,) = quaternion_stamped_batch_cdr([raw], frame)
    assert batch is not None and same_attitude(batch, ref)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.tuples(*[st.floats(allow_nan=True, allow_infinity=True) | st.floats(-1.1, 1.1)] * 4))
def test_arbitrary_quaternion_components_are_read_only_when_the_adapter_accepts(q):
    msg = numpy_to_quaternion_stamped(0, [0.0, 0.0, 0.0, 1.0], 'icrf')
    msg.quaternion.x, msg.quaternion.y, msg.quaternion.z, msg.quaternion.w = q
    raw = serialize_message(msg)
    value = quaternion_stamped_from_cdr(raw, 'icrf')
    assert_attitude_rule(raw, value)
    (batch,) = quaternion_stamped_batch_cdr([raw], 'icrf')
    assert_attitude_rule(raw, batch)
    norm = math.sqrt(sum(c * c for c in q)) if all(map(math.isfinite, q)) else math.nan
    if abs(norm - 1.0) <= TOL / 2:  # well inside: read
        assert value is not None and batch is not None


@st.composite
def cloud_messages(draw):
    """Valid stars clouds in the contract's layout or another one: fields in any order, gaps,
    an extra field, optional fields absent, one or more rows."""
    m = draw(st.integers(1, 40))
    measured, catalog = draw(unit_rows(m)), draw(unit_rows(m))
    with_id, with_mag = draw(st.booleans()), draw(st.booleans())
    ids = np.array(draw(st.lists(st.integers(1, 2**32 - 1), min_size=m, max_size=m,
                                 unique=True)), dtype=np.uint32)
    ids[np.array(draw(st.lists(st.booleans(), min_size=m, max_size=m)))] = 0  # 0 may repeat
    mags = np.array(draw(st.lists(st.floats(-30, 30, width=32) | st.just(math.nan),
                                  min_size=m, max_size=m)), dtype=np.float32)
    names = ['x', 'y', 'z', 'cat_x', 'cat_y', 'cat_z'] + ['star_id'] * with_id + \
        ['magnitude'] * with_mag + ['intensity'] * draw(st.booleans())
    order = draw(st.permutations(names)) if draw(st.booleans()) else names
    gaps = draw(st.lists(st.sampled_from([0, 0, 4, 8]), min_size=len(order),
                         max_size=len(order)))
    size = {'star_id': 4, 'magnitude': 4, 'intensity': 4}
    offsets, at = {}, 0
    for name, gap in zip(order, gaps):
        at += gap
        offsets[name] = at
        at += size.get(name, 8)
    point_step = at + draw(st.sampled_from([0, 4, 8]))
    fmt = {'star_id': '<u4', 'magnitude': '<f4', 'intensity': '<f4'}
    dtype = np.dtype({'names': order, 'formats': [fmt.get(n, '<f8') for n in order],
                      'offsets': [offsets[n] for n in order], 'itemsize': point_step})
    points = np.zeros(m, dtype=dtype)
    for i, axis in enumerate('xyz'):
        points[axis] = measured[:, i]
        points['cat_' + axis] = catalog[:, i]
    if with_id:
        points['star_id'] = ids
    if with_mag:
        points['magnitude'] = mags
    if 'intensity' in order:
        points['intensity'] = np.inf  # an extra field is ignored, whatever it holds
    height = draw(st.sampled_from([h for h in (1, 2, 3, 5) if m % h == 0]))
    frame = draw(FRAMES)
    msg = PointCloud2()
    msg.header.stamp.sec, msg.header.stamp.nanosec = draw(STAMPS)
    msg.header.frame_id = frame
    msg.height, msg.width = height, m // height
    msg.fields = [PointField(name=n, offset=offsets[n],
                             datatype={'star_id': U32, 'magnitude': F32,
                                       'intensity': F32}.get(n, F64), count=1) for n in order]
    msg.is_bigendian = False
    msg.point_step = point_step
    msg.row_step = point_step * (m // height)
    msg.data = points.tobytes()
    msg.is_dense = draw(st.booleans())
    return frame, serialize_message(msg)


@settings(max_examples=300, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(cloud_messages(), min_size=1, max_size=4))
def test_random_valid_clouds_are_read_with_the_adapters_values(cases):
    for frame, raw in cases:
        ref = adapter_stars(raw, frame)
        assert not isinstance(ref, str)
        for expected in (frame, None):
            value = stars_from_cdr(raw, expected, MAX_POINTS)
            assert value is not None
            assert same_stars(value, ref)
        assert stars_from_cdr(raw, frame + 'x', MAX_POINTS) is None
        assert stars_from_cdr(raw, frame, ref[1].count - 1) is None  # max_points: not proven
    frame = cases[0][0]
    raws = [raw for _, raw in cases]
    for raw, value in zip(raws, stars_batch_cdr(raws, frame, MAX_POINTS)):
        ref = adapter_stars(raw, frame)
        if isinstance(ref, str):  # another frame than the first cloud's
            assert value is None
        else:
            assert value is not None and same_stars(value, ref)


# -- (b) malformed messages -------------------------------------------------------------------
#: The paper bag of EXPOSURES exposures and the node's configuration (module fixtures).
bag = test_batch_decoding.bag
cfg = test_batch_decoding.cfg


def _raw_items(path):
    """``(kind, tracker, cdr_bytes, log_time_ns)`` of every tracker message."""
    with open_bag(path) as reader:
        return [(m.topic.split('/')[2], m.topic.split('/')[1], m.cdr_bytes, m.log_time_ns)
                for m in reader.messages()]


def _att(raw, **kw):
    """The attitude ``raw`` deserialized, changed (``frame``, ``sec``, ``nanosec``, ``q``),
    serialized again."""
    msg = deserialize_message(raw, QuaternionStamped)
    if 'frame' in kw:
        msg.header.frame_id = kw['frame']
    if 'sec' in kw:
        msg.header.stamp.sec = kw['sec']
    if 'nanosec' in kw:
        msg.header.stamp.nanosec = kw['nanosec']
    if 'q' in kw:
        msg.quaternion.x, msg.quaternion.y, msg.quaternion.z, msg.quaternion.w = kw['q']
    return serialize_message(msg)


def _be_attitude(raw):
    """The same QuaternionStamped in big-endian CDR (encapsulation 00 00)."""
    msg = deserialize_message(raw, QuaternionStamped)
    frame = msg.header.frame_id.encode() + b'\0'
    body = struct.pack('>iII', msg.header.stamp.sec, msg.header.stamp.nanosec, len(frame))
    body += frame
    body += b'\0' * (-len(body) % 8)
    q = msg.quaternion
    return b'\x00\x00\x00\x00' + body + struct.pack('>4d', q.x, q.y, q.z, q.w)


def _frame_bytes_replaced(raw, new_frame_bytes):
    """``raw`` with the frame id's bytes (NUL included, same length) replaced."""
    (length,) = struct.unpack_from('<I', raw, 12)
    assert len(new_frame_bytes) == length
    return raw[:16] + new_frame_bytes + raw[16 + length:]


def bad_attitudes(raw):
    """~35 attitude byte strings: refused by the adapter, undecodable, or accepted but unusual."""
    q = quaternion_stamped_to_numpy(deserialize_message(raw, QuaternionStamped))[1]
    x, y, z, w = q.tolist()
    (length,) = struct.unpack_from('<I', raw, 12)
    return {
        'wrong frame': _att(raw, frame='st1'),
        'empty frame': _att(raw, frame=''),
        'frame with a space': _att(raw, frame='icrf '),
        'frame upper case': _att(raw, frame='ICRF'),
        'negative sec': _att(raw, sec=-1),
        'sec int32 min': _att(raw, sec=-2**31),
        'nanosec of 1 s': _att(raw, nanosec=10**9),
        'nanosec uint32 max': _att(raw, nanosec=2**32 - 1),
        'NaN': _att(raw, q=(math.nan, y, z, w)),
        'Inf': _att(raw, q=(x, math.inf, z, w)),
        '-Inf': _att(raw, q=(x, y, z, -math.inf)),
        'non-unit': _att(raw, q=tuple(1.01 * c for c in (x, y, z, w))),
        'norm just beyond the tolerance': _att(raw, q=tuple(
            (1 + 1.001 * TOL) * c for c in (x, y, z, w))),
        'huge component': _att(raw, q=(1e300, y, z, w)),
        'zero quaternion': _att(raw, q=(0.0, 0.0, 0.0, 0.0)),
        'ok: norm inside tolerance by less than the margin': _att(raw, q=tuple(
            (1 + TOL - 1e-13) * c for c in (x, y, z, w))),
        'ok: zero stamp': _att(raw, sec=0, nanosec=0),
        'ok: largest stamp': _att(raw, sec=2**31 - 1, nanosec=10**9 - 1),
        'ok: -q': _att(raw, q=(-x, -y, -z, -w)),
        'ok: identity': _att(raw, q=(0.0, 0.0, 0.0, 1.0)),
        'ok: options bytes set': raw[:2] + b'\x12\x34' + raw[4:],
        'ok: trailing bytes': raw + b'\0' * 8,
        'big-endian encapsulation': _be_attitude(raw),
        'encapsulation 00 02': raw[:1] + b'\x02' + raw[2:],
        'encapsulation 01 01': b'\x01' + raw[1:],
        'truncated by one byte': raw[:-1],
        'truncated to the encapsulation': raw[:4],
        'three bytes': raw[:3],
        'empty': b'',
        'frame length past the end': raw[:12] + struct.pack('<I', 2**31) + raw[16:],
        'frame length 0': raw[:12] + struct.pack('<I', 0) + raw[16:],
        'frame length one longer': raw[:12] + struct.pack('<I', length + 1) + raw[16:],
        'frame without NUL': _frame_bytes_replaced(raw, b'icrfx'),
        'frame with inner NUL': _frame_bytes_replaced(raw, b'ic\0f\0'),
        'frame not UTF-8': _frame_bytes_replaced(raw, b'ic\xffr\0'),
    }


def _cloud(raw, **kw):
    """The cloud ``raw`` deserialized, with attributes (``header_*`` for the header) replaced,
    serialized again."""
    msg = deserialize_message(raw, PointCloud2)
    for key, value in kw.items():
        if key == 'frame':
            msg.header.frame_id = value
        elif key in ('sec', 'nanosec'):
            setattr(msg.header.stamp, key, value)
        else:
            setattr(msg, key, value)
    return serialize_message(msg)


def bad_clouds(raw, tracker, max_points):
    """~35 cloud byte strings: refused, undecodable, or accepted but unusual."""
    msg = deserialize_message(raw, PointCloud2)
    points = np.frombuffer(bytes(msg.data), dtype=np.dtype({
        'names': ['m', 'c', 'id', 'mag'], 'formats': [('<f8', (3,)), ('<f8', (3,)), '<u4', '<f4'],
        'offsets': [0, 24, 48, 52], 'itemsize': 56})).copy()
    assert msg.point_step == 56 and msg.height == 1
    fields = list(msg.fields)

    def with_points(p):
        return _cloud(raw, data=p.tobytes(), width=len(p), row_step=56 * len(p))

    def field_changed(name, **change):
        return [PointField(name=f.name, offset=change.get('offset', f.offset),
                           datatype=change.get('datatype', f.datatype),
                           count=change.get('count', f.count)) if f.name == name else f
                for f in fields]

    nan_m, non_unit, inf_mag, nan_mag, dup_id, margin, zero_ids = (points.copy()
                                                                   for _ in range(7))
    nan_m['m'][1, 0] = np.nan
    non_unit['c'][2] *= 1.001
    inf_mag['mag'][0] = np.inf
    nan_mag['mag'][0] = np.nan
    dup_id['id'][:2] = 77
    margin['m'][0] *= 1.0 + TOL - 1e-13
    zero_ids['id'][:] = 0
    two_rows = np.concatenate([points, points])
    two_rows['id'][len(points):] = 0
    many = np.concatenate([points] * (max_points // len(points) + 1))
    many['id'] = np.arange(1, len(many) + 1)
    stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    contract = serialize_message(stars_to_pointcloud2(stamp_ns, tracker, StarArrays(
        points['m'].copy(), points['c'].copy(), points['id'].copy(), points['mag'].copy())))
    parsed = read_pointcloud2(raw)
    data_at = len(raw) - 1 - len(parsed.data)  # the data, then the is_dense byte, at the end
    steps_at = data_at - 12
    bigendian_at = steps_at - 4  # is_bigendian then 3 bytes of padding (fields end 4-aligned)
    assert raw[bigendian_at] == 0 and struct.unpack_from('<I', raw, steps_at)[0] == 56
    first_name_at = 4 + 12 + len(tracker) + 1
    first_name_at += -first_name_at % 4
    first_name_at += 12 + 4  # height, width, len(fields), then len(name)
    assert raw[first_name_at:first_name_at + 2] == b'x\0'
    return {
        'wrong frame': _cloud(raw, frame='icrf'),
        'negative sec': _cloud(raw, sec=-5),
        'nanosec of 1 s': _cloud(raw, nanosec=10**9),
        'missing field x': _cloud(raw, fields=[f for f in fields if f.name != 'x']),
        'cat_x FLOAT32': _cloud(raw, fields=field_changed('cat_x', datatype=F32)),
        'count 2': _cloud(raw, fields=field_changed('y', count=2)),
        'count 0': _cloud(raw, fields=field_changed('z', count=0)),
        'field twice': _cloud(raw, fields=fields + fields[:1]),
        'overlapping fields': _cloud(raw, fields=field_changed('y', offset=4)),
        'field beyond point_step': _cloud(raw, fields=field_changed('magnitude', offset=54)),
        'point_step too small': _cloud(raw, point_step=40, row_step=40 * msg.width),
        'row_step short': _cloud(raw, row_step=msg.row_step - 1),
        'data one byte short': _cloud(raw, data=bytes(msg.data)[:-1]),
        'data one byte long': _cloud(raw, data=bytes(msg.data) + b'\0'),
        'big-endian': _cloud(raw, is_bigendian=True),
        'NaN measured': with_points(nan_m),
        'non-unit catalogue vector': with_points(non_unit),
        'Inf magnitude': with_points(inf_mag),
        'duplicate star id': with_points(dup_id),
        'too many points': with_points(many),
        'height 0': _cloud(raw, height=0),
        'ok: NaN magnitude': with_points(nan_mag),
        'ok: every id 0': with_points(zero_ids),
        'ok: norm inside tolerance by less than the margin': with_points(margin),
        'ok: padded row': _cloud(raw, row_step=msg.row_step + 8,
                                 data=bytes(msg.data) + b'\0' * 8),
        'ok: two rows': _cloud(raw, height=2, data=two_rows.tobytes()),
        'ok: empty cloud': _cloud(raw, width=0, row_step=0, data=b''),
        'ok: fields reversed': _cloud(raw, fields=fields[::-1]),
        'ok: contract writer': contract,
        'ok: trailing bytes': raw + b'\0' * 4,
        'ok: is_dense false': raw[:-1] + b'\x00',
        'is_bigendian byte 2': raw[:bigendian_at] + b'\x02' + raw[bigendian_at + 1:],
        'is_dense byte 2': raw[:-1] + b'\x02',
        'big-endian encapsulation flag on little-endian bytes': raw[:1] + b'\x00' + raw[2:],
        'truncated in the data': raw[:data_at + 10],
        'truncated in the fields': raw[:first_name_at + 1],
        'n_data past the end': raw[:steps_at + 8] + struct.pack('<I', 2**32 - 1)
        + raw[steps_at + 12:],
        'n_fields huge': raw[:first_name_at - 8] + struct.pack('<I', 2**30)
        + raw[first_name_at - 4:],
        'field name without NUL': raw[:first_name_at + 1] + b'q' + raw[first_name_at + 2:],
        'field name not UTF-8': raw[:first_name_at] + b'\xff' + raw[first_name_at + 1:],
        'frame length past the end': raw[:12] + struct.pack('<I', 2**31) + raw[16:],
    }


def _first(items, kind, tracker):
    return next(r for k, t, r, _ in items if (k, t) == (kind, tracker))


def _check_malformed(cases, read_one, read_batch, reference, assert_rule, left, not_plain):
    """Every case read alone and in one batch: None or the adapter's values; the ``ok: `` cases
    and ``left`` are accepted by rclpy + the adapter (``left`` not proven by the wire reader,
    the others read); ``not_plain`` are left to rclpy whatever it makes of them; every other
    case is refused by the adapter or undecodable, and None."""
    assert len(cases) >= 30
    values = read_batch(list(cases.values()))
    for (name, bad), batch in zip(cases.items(), values):
        value = read_one(bad)
        assert_rule(bad, value)
        assert_rule(bad, batch)
        ref = reference(bad)
        if name.startswith('ok: ') or name in left:
            assert not isinstance(ref, str), name
            if name in left:
                assert value is None and batch is None, name
            else:  # a plain valid message is read, not left to the adapter
                assert value is not None and batch is not None, name
        elif name in not_plain:
            assert value is None, name
        else:
            assert isinstance(ref, str), name
            assert value is None and batch is None, name


def test_malformed_attitudes_are_none_or_the_adapters_values(bag):
    raw = _first(_raw_items(bag), 'attitude', 'st1')
    _check_malformed(
        bad_attitudes(raw), lambda r: quaternion_stamped_from_cdr(r, 'icrf'),
        lambda rs: quaternion_stamped_batch_cdr(rs, 'icrf'), adapter_attitude,
        assert_attitude_rule,
        left=('ok: norm inside tolerance by less than the margin', 'big-endian encapsulation'),
        not_plain=('frame without NUL', 'frame with inner NUL', 'frame not UTF-8',
                   'frame length one longer'))


def test_malformed_clouds_are_none_or_the_adapters_values(bag, cfg):
    raw = _first(_raw_items(bag), 'stars', 'st2')
    max_points = cfg.max_stars_per_frame
    _check_malformed(
        bad_clouds(raw, 'st2', max_points), lambda r: stars_from_cdr(r, 'st2', max_points),
        lambda rs: stars_batch_cdr(rs, 'st2', max_points),
        lambda r: adapter_stars(r, 'st2', max_points),
        lambda r, v: assert_stars_rule(r, v, 'st2', max_points),
        left=('ok: norm inside tolerance by less than the margin', 'ok: padded row',
              'ok: empty cloud'),
        not_plain=('is_dense byte 2', 'is_bigendian byte 2', 'field name without NUL',
                   'field name not UTF-8', 'big-endian encapsulation flag on little-endian '
                   'bytes'))


def _stream(bag, cfg):
    """The bag's CDR bytes with every decodable malformation of both kinds in it: each replaces
    one valid message in the second half and is also inserted early on."""
    items = _raw_items(bag)
    bad = []
    for tracker in ('st1', 'st2'):
        bad += [('attitude', tracker, r) for r in bad_attitudes(
            _first(items, 'attitude', tracker)).values()]
        bad += [('stars', tracker, r) for r in bad_clouds(
            _first(items, 'stars', tracker), tracker, cfg.max_stars_per_frame).values()]
    return test_batch_decoding.with_malformations(
        items, [(k, t, r) for k, t, r in bad if _decodes(k, r)])


def _decodes(kind, raw):
    try:
        deserialize_message(bytes(raw), MSG_CLASS[kind])
    except Exception:  # noqa: BLE001
        return False
    return True


def _rclpy(kind):
    return lambda raw: deserialize_message(bytes(raw), MSG_CLASS[kind])


def _builtin(kind, raw):
    return decode_tracker_message(MSGTYPE[kind], raw)


def _feed(cfg):
    refused = []
    return EngineFeed(AlignmentEngine(cfg),
                      on_refused=lambda *a: refused.append(_refusal(*a))), refused


def _outcome(feed, refused, outs):
    return (refused, [[_update_key(u) for u in o.updates] for o in outs],
            [len(o.attitudes) for o in outs],
            {t: dict(c) for t, c in feed.engine.counters.items()})


def _run_messages(items, cfg):
    """The live path of today: rclpy messages through EngineFeed.attitude / stars."""
    feed, refused = _feed(cfg)
    outs = [(feed.attitude if k == 'attitude' else feed.stars)(t, _rclpy(k)(r), rt)
            for k, t, r, rt in items]
    return _outcome(feed, refused, outs)


def test_cdr_feed_equals_the_message_feed_on_malformed_input(bag, cfg):
    """attitude_cdr / stars_cdr (rclpy fallback, as the node would) and many_cdr (built-in
    decoder fallback, as process) give the refusals, updates, attitudes and counters of the
    message path, message by message."""
    items = _stream(bag, cfg)
    reference = _run_messages(items, cfg)
    refused = reference[0]
    assert len(refused) > 60
    assert {r[2].value for r in refused} >= {
        'wrong_frame_id', 'bad_stamp', 'non_finite_value', 'non_unit_vector',
        'non_unit_quaternion', 'duplicate_star_id', 'too_many_stars', 'bad_cloud_layout'}
    # the malformations replace most messages of the second half: updates from the first
    assert sum(map(len, reference[1])) >= EXPOSURES // 3

    asked = []

    def counted(kind, raw):
        asked.append(raw)
        return _rclpy(kind)(raw)

    feed, got = _feed(cfg)
    outs = [(feed.attitude_cdr if k == 'attitude' else feed.stars_cdr)(
        t, r, rt, lambda raw, k=k: counted(k, raw)) for k, t, r, rt in items]
    assert _outcome(feed, got, outs) == reference
    # the wire readers read the bag's own messages; only malformed ones were deserialized
    plain = {r for _, _, r, _ in _raw_items(bag)}
    assert asked and not plain & set(asked)
    for chunk in (1, 7, 512):
        feed, got = _feed(cfg)
        outs = []
        asked.clear()
        for i in range(0, len(items), chunk):
            outs += feed.many_cdr(items[i:i + chunk], counted)
        assert _outcome(feed, got, outs) == reference, chunk
        assert asked and not plain & set(asked)
        feed, got = _feed(cfg)
        assert _outcome(feed, got, feed.many_cdr(items, _builtin)) == reference


def test_undecodable_bytes_raise_the_deserializers_error_and_count_nothing(bag, cfg):
    """Bytes the fallback cannot decode: its exception leaves the feed unchanged and nothing is
    counted (rclpy: as the node's typed subscription, whose rmw drops such a sample before any
    callback; decode_tracker_message: BagError, which ends ``process`` as before)."""
    items = _raw_items(bag)
    undecodable = [('attitude', 'st1', r) for r in bad_attitudes(
        _first(items, 'attitude', 'st1')).values() if not _decodes('attitude', r)]
    undecodable += [('stars', 'st2', r) for r in bad_clouds(
        _first(items, 'stars', 'st2'), 'st2', cfg.max_stars_per_frame).values()
        if not _decodes('stars', r)]
    assert len(undecodable) >= 12
    for kind, tracker, raw in undecodable:
        feed, refused = _feed(cfg)
        single = feed.attitude_cdr if kind == 'attitude' else feed.stars_cdr
        with pytest.raises(Exception) as rclpy_error:
            _rclpy(kind)(raw)
        with pytest.raises(type(rclpy_error.value)) as err:
            single(tracker, raw, 0, _rclpy(kind))
        assert str(err.value) == str(rclpy_error.value)
        try:
            _builtin(kind, raw)
        except BagError as exc:
            with pytest.raises(BagError, match='cannot decode') as err:
                feed.many_cdr([(kind, tracker, raw, 0)], _builtin)
            assert str(err.value) == str(exc)
        else:  # big-endian CDR: the built-in decoder reads it, and so does many_cdr
            assert not isinstance(raw, str) and raw[1] == 0
        assert not refused and not any(feed.engine.counters.values())


# -- (c) byte-level fuzz --------------------------------------------------------------------
def _check_any_attitude(raw):
    value = quaternion_stamped_from_cdr(raw, 'icrf')
    assert_attitude_rule(raw, value)
    if value is not None:  # the built-in decoder (process's fallback) agrees too
        ref = quaternion_stamped_to_numpy(decode_tracker_message(ATTITUDE_MSGTYPE, raw), 'icrf')
        assert same_attitude(value, ref)
    return value


def _check_any_cloud(raw, tracker):
    value = stars_from_cdr(raw, tracker, MAX_POINTS)
    assert_stars_rule(raw, value, tracker)
    if value is not None:
        msg = decode_tracker_message(STARS_MSGTYPE, raw)
        assert same_stars(value, (star_cloud_stamp_ns(msg), pointcloud2_to_stars(msg, tracker)))
    return value


def test_every_truncation_is_none(bag):
    items = _raw_items(bag)
    att, cloud = _first(items, 'attitude', 'st1'), _first(items, 'stars', 'st2')
    assert _check_any_attitude(att) is not None and _check_any_cloud(cloud, 'st2') is not None
    for n in range(len(att)):
        assert _check_any_attitude(att[:n]) is None
        assert _check_any_attitude(memoryview(att)[:n]) is None
    for n in range(len(cloud)):
        assert _check_any_cloud(cloud[:n], 'st2') is None
    assert quaternion_stamped_batch_cdr([att[:n] for n in range(len(att))], 'icrf') == \
        [None] * len(att)
    assert stars_batch_cdr([cloud[:n] for n in range(len(cloud))], 'st2', MAX_POINTS) == \
        [None] * len(cloud)


@pytest.mark.parametrize('kind', ['attitude', 'stars'])
def test_random_byte_flips_never_raise_nor_read_what_the_fallback_refuses(bag, kind):
    """2000 variants of one message, 1 to 3 bytes set to random values (half of them in the
    first 120 bytes: header, sizes, fields); each single and batch read either None or the
    adapter's values. Flips in the data or the quaternion keep many variants valid: the test
    asserts that some are read and some are not."""
    tracker = 'st1' if kind == 'attitude' else 'st2'
    raw = _first(_raw_items(bag), kind, tracker)
    rng = np.random.default_rng(20261216)
    variants = []
    for _ in range(2000):
        b = bytearray(raw)
        for _ in range(int(rng.integers(1, 4))):
            span = 120 if rng.random() < 0.5 else len(b)
            b[int(rng.integers(0, min(span, len(b))))] = int(rng.integers(0, 256))
        variants.append(bytes(b))
    if kind == 'attitude':
        values = [_check_any_attitude(v) for v in variants]
        batch = quaternion_stamped_batch_cdr(variants, 'icrf')
        for v, value in zip(variants, batch):
            assert_attitude_rule(v, value)
    else:
        values = [_check_any_cloud(v, tracker) for v in variants]
        batch = stars_batch_cdr(variants, tracker, MAX_POINTS)
        for v, value in zip(variants, batch):
            assert_stars_rule(v, value, tracker)
    read = sum(v is not None for v in values)
    assert 100 < read < len(variants) - 100


def test_other_buffer_types_read_alike_and_non_buffers_are_none(bag):
    """bytearray, a memoryview (also of another item size), a uint8 array: the same values as
    the bytes; a str, None, an int, a 2-D non-contiguous view: None, no exception."""
    items = _raw_items(bag)
    att, cloud = _first(items, 'attitude', 'st1'), _first(items, 'stars', 'st2')
    ref_att, ref_cloud = adapter_attitude(att), adapter_stars(cloud, 'st2')
    padded = bytes(cloud) + b'\0' * (-len(cloud) % 8)  # trailing bytes are ignored
    for raw in (bytearray(att), memoryview(att), np.frombuffer(att, np.uint8)):
        assert same_attitude(quaternion_stamped_from_cdr(raw, 'icrf'), ref_att)
    for raw in (bytearray(cloud), memoryview(cloud), np.frombuffer(cloud, np.uint8),
                memoryview(padded).cast('d')):
        assert same_stars(stars_from_cdr(raw, 'st2', MAX_POINTS), ref_cloud)
    strided = np.frombuffer(bytes(cloud) * 2, np.uint8).reshape(2, -1)[:, ::2]
    for odd in (att.decode('latin-1'), None, 7, strided):
        assert quaternion_stamped_from_cdr(odd, 'icrf') is None
        assert stars_from_cdr(odd, 'st2', MAX_POINTS) is None
