"""Tests of msg_adapters: round trips and every validation error."""

from __future__ import annotations

import array
import math
from types import SimpleNamespace
import warnings

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import QuaternionStamped
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray, Header

from startracker_align.core.rotations import validate_unit_quat
from startracker_align.core.types import StarFrame
from msg_adapters import (
    AdapterError,
    attitude_covariance_to_numpy,
    diagnostic_array_stamp_ns,
    diagnostic_array_to_dicts,
    ellipsoid_to_numpy,
    format_diagnostic_value,
    make_diagnostic_array,
    numpy_to_attitude_covariance,
    numpy_to_diagnostic_status,
    numpy_to_ellipsoid,
    numpy_to_quaternion_stamped,
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    stamp_ns_to_time,
    star_cloud_stamp_ns,
    stars_to_pointcloud2,
    time_to_stamp_ns,
)
from msg_adapters import star_cloud
from msg_adapters.errors import AdapterReason

NS = 1_000_000_000
F64, U32, F32 = PointField.FLOAT64, PointField.UINT32, PointField.FLOAT32
CONTRACT_LAYOUT = {
    'x': (0, F64), 'y': (8, F64), 'z': (16, F64),
    'cat_x': (24, F64), 'cat_y': (32, F64), 'cat_z': (40, F64),
    'star_id': (48, U32), 'magnitude': (52, F32),
}
NP_TYPES = {F64: '<f8', U32: '<u4', F32: '<f4', PointField.INT16: '<i2', PointField.UINT8: 'u1'}


def random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_stars(rng: np.random.Generator, m: int) -> StarFrame:
    ids = rng.choice(np.arange(1, 9111, dtype=np.uint32), size=m, replace=False)
    ids[: m // 3] = 0  # unknown ids may repeat
    mag = rng.uniform(-1.5, 6.5, size=m).astype(np.float32)
    mag[::4] = np.nan
    return StarFrame(random_unit(rng, m), random_unit(rng, m), ids, mag)


def encode_cloud(
    stars: StarFrame,
    layout: dict[str, tuple[int, int]] = CONTRACT_LAYOUT,
    point_step: int = 56,
    height: int = 1,
    row_pad: int = 0,
    frame_id: str = 'st1',
    stamp_ns: int = 5 * NS + 7,
    extra_field_order: list[str] | None = None,
) -> PointCloud2:
    """A cloud of ``stars`` in an arbitrary layout (fields named by ``layout``)."""
    m = stars.count
    assert m % height == 0
    width = m // height
    dtype = np.dtype({'names': list(layout), 'offsets': [o for o, _ in layout.values()],
                      'formats': [NP_TYPES[t] for _, t in layout.values()],
                      'itemsize': point_step})
    points = np.zeros(m, dtype=dtype)
    source = {'star_id': stars.star_id, 'magnitude': stars.magnitude}
    for i, axis in enumerate('xyz'):
        source[axis] = stars.measured_unit[:, i]
        source['cat_' + axis] = stars.catalog_unit[:, i]
    for name in layout:
        if name in source:
            points[name] = source[name]
        else:
            points[name] = 7  # some value in an extra field
    rows = points.tobytes()
    row_len = width * point_step
    data = b''.join(rows[r * row_len:(r + 1) * row_len] + b'\xab' * row_pad
                    for r in range(height))
    names = extra_field_order or list(layout)
    fields = [PointField(name=n, offset=layout[n][0], datatype=layout[n][1], count=1)
              for n in names]
    return PointCloud2(
        header=Header(stamp=stamp_ns_to_time(stamp_ns), frame_id=frame_id),
        height=height, width=width, fields=fields, is_bigendian=False,
        point_step=point_step, row_step=row_len + row_pad,
        data=array.array('B', data), is_dense=True)


def assert_stars_equal(a: StarFrame, b: StarFrame) -> None:
    """Bit-exact equality (NaN magnitudes included)."""
    assert a.measured_unit.dtype == b.measured_unit.dtype == np.float64
    assert a.measured_unit.tobytes() == b.measured_unit.tobytes()
    assert a.catalog_unit.tobytes() == b.catalog_unit.tobytes()
    assert a.star_id.dtype == b.star_id.dtype == np.uint32
    assert np.array_equal(a.star_id, b.star_id)
    assert a.magnitude.dtype == b.magnitude.dtype == np.float32
    assert a.magnitude.tobytes() == b.magnitude.tobytes()


def as_namespace(cloud: PointCloud2, **changes) -> SimpleNamespace:
    """A duck-typed copy of ``cloud`` with ``changes`` (to send values rclpy would refuse)."""
    attrs = {k: getattr(cloud, k) for k in (
        'header', 'height', 'width', 'fields', 'is_bigendian', 'point_step', 'row_step', 'data',
        'is_dense')}
    attrs.update(changes)
    return SimpleNamespace(**attrs)


# --------------------------------------------------------------------------------- stamps

@pytest.mark.parametrize('stamp_ns', [0, 1, NS - 1, NS, 1_700_000_000 * NS + 123_456_789,
                                      (2**31 - 1) * NS + NS - 1])
def test_stamp_round_trip(stamp_ns):
    t = stamp_ns_to_time(stamp_ns)
    assert t.sec == stamp_ns // NS and t.nanosec == stamp_ns % NS
    assert time_to_stamp_ns(t) == stamp_ns


@pytest.mark.parametrize('stamp_ns, match', [
    (-1, r'stamp_ns: expected an integer in \[0, '),
    (2**31 * NS, r'stamp_ns: expected an integer in \[0, '),
    (1.5, 'stamp_ns: expected an integer, got float'),
    (True, 'stamp_ns: expected an integer, got bool'),
])
def test_stamp_writer_rejects(stamp_ns, match):
    with pytest.raises(AdapterError, match=match):
        stamp_ns_to_time(stamp_ns)


@pytest.mark.parametrize('sec, nanosec, match', [
    (0, -1, r'header.stamp.nanosec: expected an integer in \[0, 999999999\], got -1'),
    (0, NS, r'header.stamp.nanosec: expected an integer in \[0, 999999999\], got 1000000000'),
    (-3, 0, r'header.stamp.sec: expected an integer in \[0, 2147483647\], got -3'),
    (1.0, 0, 'header.stamp.sec: expected an integer, got float'),
])
def test_stamp_reader_rejects(sec, nanosec, match):
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec),
                                                 frame_id='icrf'),
                          quaternion=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0))
    with pytest.raises(AdapterError, match=match):
        quaternion_stamped_to_numpy(msg)


def test_adapter_error_is_value_error_with_field_and_problem():
    err = AdapterError('header.frame_id', "expected frame 'icrf', got 'st1'")
    assert isinstance(err, ValueError)
    assert err.field == 'header.frame_id'
    assert str(err) == "header.frame_id: expected frame 'icrf', got 'st1'"


# ------------------------------------------------------------------ QuaternionStamped

def test_quaternion_round_trip_bit_exact():
    rng = np.random.default_rng(1)
    for k in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)  # both signs of w on purpose: no canonicalisation on the wire
        stamp_ns = int(rng.integers(0, 2**31 * NS))
        msg = numpy_to_quaternion_stamped(stamp_ns, q, 'icrf')
        assert msg.header.frame_id == 'icrf'
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp_ns, NS)
        stamp_back, q_back = quaternion_stamped_to_numpy(msg, expected_frame_id='icrf')
        assert stamp_back == stamp_ns
        assert q_back.dtype == np.float64 and q_back.shape == (4,)
        assert q_back.tobytes() == q.tobytes()


def test_quaternion_order_is_xyzw():
    msg = numpy_to_quaternion_stamped(3, [0.6, 0.0, 0.0, 0.8], 'st1')
    assert (msg.quaternion.x, msg.quaternion.y, msg.quaternion.z, msg.quaternion.w) == (
        0.6, 0.0, 0.0, 0.8)
    _, q = quaternion_stamped_to_numpy(msg)
    assert q.tolist() == [0.6, 0.0, 0.0, 0.8]


def _quat_msg(x=0.0, y=0.0, z=0.0, w=1.0, frame='icrf'):
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2),
                                                  frame_id=frame),
                           quaternion=SimpleNamespace(x=x, y=y, z=z, w=w))


@pytest.mark.parametrize('kwargs, match', [
    (dict(x=math.nan), r'quaternion.x: expected a finite value, got nan'),
    (dict(w=math.inf), r'quaternion.w: expected a finite value, got inf'),
    (dict(w=1.01), r'quaternion: .*not unit: norm 1.01'),
    (dict(w=1.0 + 2e-6), r'quaternion: .*not unit'),
    (dict(y='0'), r'quaternion.y: expected a float, got str'),
    (dict(frame='st1'), r"header.frame_id: expected frame 'icrf', got 'st1'"),
])
def test_quaternion_reader_rejects(kwargs, match):
    with pytest.raises(AdapterError, match=match):
        quaternion_stamped_to_numpy(_quat_msg(**kwargs), expected_frame_id='icrf')


def test_quaternion_unit_tolerance_is_a_parameter():
    msg = _quat_msg(w=1.0 + 5e-6)
    with pytest.raises(AdapterError, match='not unit'):
        quaternion_stamped_to_numpy(msg)
    _, q = quaternion_stamped_to_numpy(msg, unit_tolerance=1e-5)
    assert q[3] == 1.0 + 5e-6


@pytest.mark.parametrize('msg, match', [
    (SimpleNamespace(header=_quat_msg().header), r'^quaternion: missing field'),
    (SimpleNamespace(quaternion=_quat_msg().quaternion), r'^header: missing field'),
    (SimpleNamespace(header=SimpleNamespace(stamp=Time()), quaternion=_quat_msg().quaternion),
     r'^header.frame_id: missing field'),
    (SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0), frame_id=''),
                     quaternion=_quat_msg().quaternion), r'^header.stamp.nanosec: missing field'),
    (SimpleNamespace(header=_quat_msg().header, quaternion=SimpleNamespace(x=0.0, y=0.0, z=0.0)),
     r'^quaternion.w: missing field'),
])
def test_quaternion_reader_missing_fields(msg, match):
    with pytest.raises(AdapterError, match=match):
        quaternion_stamped_to_numpy(msg)


@pytest.mark.parametrize('stamp_ns, q, frame, match', [
    (0, [0.0, 0.0, 1.0], 'icrf', r'q_xyzw: .*shape \(4,\), got \(3,\)'),
    (0, [0.0, 0.0, 0.0, 2.0], 'icrf', r'q_xyzw: .*not unit'),
    (0, [0.0, 0.0, math.nan, 1.0], 'icrf', r'q_xyzw: .*non-finite'),
    (-5, [0.0, 0.0, 0.0, 1.0], 'icrf', r'stamp_ns: expected an integer in'),
    (0, [0.0, 0.0, 0.0, 1.0], '', r'frame_id: expected a non-empty frame name'),
    (0, [0.0, 0.0, 0.0, 1.0], None, r'frame_id: expected a string, got NoneType'),
])
def test_quaternion_writer_rejects(stamp_ns, q, frame, match):
    with pytest.raises(AdapterError, match=match):
        numpy_to_quaternion_stamped(stamp_ns, q, frame)


# ------------------------------------------------------------------------ star cloud

def test_star_cloud_round_trip_bit_exact():
    rng = np.random.default_rng(2)
    for m in (1, 2, 7, 40):
        stars = random_stars(rng, m)
        msg = stars_to_pointcloud2(123 * NS + 456, 'st2', stars)
        back = pointcloud2_to_stars(msg, expected_frame_id='st2')
        assert_stars_equal(back, stars)
        assert star_cloud_stamp_ns(msg, 'st2') == 123 * NS + 456


def test_star_cloud_writer_uses_exactly_the_contract_layout():
    stars = random_stars(np.random.default_rng(3), 5)
    msg = stars_to_pointcloud2(1, 'st1', stars)
    assert msg.header.frame_id == 'st1'
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 5, 56, 56 * 5)
    assert msg.is_dense is True and msg.is_bigendian is False
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, 8, 1), ('y', 8, 8, 1), ('z', 16, 8, 1), ('cat_x', 24, 8, 1),
        ('cat_y', 32, 8, 1), ('cat_z', 40, 8, 1), ('star_id', 48, 6, 1), ('magnitude', 52, 7, 1)]
    assert len(msg.data) == 56 * 5
    raw = bytes(msg.data)
    # point 3, field cat_y at offset 32 (little-endian float64) and star_id at 48 (uint32)
    assert np.frombuffer(raw[3 * 56 + 32:3 * 56 + 40], '<f8')[0] == stars.catalog_unit[3, 1]
    assert np.frombuffer(raw[3 * 56 + 48:3 * 56 + 52], '<u4')[0] == stars.star_id[3]


def test_star_cloud_zero_stars_is_a_valid_empty_cloud():
    empty = StarFrame(np.zeros((0, 3)), np.zeros((0, 3)))
    msg = stars_to_pointcloud2(9, 'st1', empty)
    assert (msg.width, msg.row_step, len(msg.data)) == (0, 0, 0)
    back = pointcloud2_to_stars(msg, 'st1')
    assert back.count == 0
    assert back.measured_unit.shape == (0, 3) and back.catalog_unit.shape == (0, 3)


def test_star_cloud_fields_found_by_name_reordered_and_with_extras():
    stars = random_stars(np.random.default_rng(4), 6)
    layout = {  # other offsets, other order, an extra field in between, padding at the end
        'magnitude': (0, F32), 'star_id': (4, U32), 'cat_z': (8, F64), 'intensity': (16, F32),
        'x': (20, F64), 'cat_x': (28, F64), 'ring': (36, PointField.INT16), 'z': (38, F64),
        'y': (46, F64), 'cat_y': (54, F64),
    }
    order = ['ring', 'y', 'x', 'intensity', 'cat_y', 'z', 'magnitude', 'cat_x', 'cat_z',
             'star_id']
    msg = encode_cloud(stars, layout, point_step=72, extra_field_order=order)
    assert_stars_equal(pointcloud2_to_stars(msg), stars)


def test_star_cloud_optional_fields_absent_mean_unknown():
    stars = random_stars(np.random.default_rng(5), 4)
    layout = {k: v for k, v in CONTRACT_LAYOUT.items() if k not in ('star_id', 'magnitude')}
    back = pointcloud2_to_stars(encode_cloud(stars, layout, point_step=48))
    assert back.measured_unit.tobytes() == stars.measured_unit.tobytes()
    assert back.star_id.tolist() == [0, 0, 0, 0]
    assert np.isnan(back.magnitude).all() and back.magnitude.dtype == np.float32


def test_star_cloud_several_rows_and_padded_rows():
    stars = random_stars(np.random.default_rng(6), 12)
    assert_stars_equal(pointcloud2_to_stars(encode_cloud(stars, height=3)), stars)
    assert_stars_equal(pointcloud2_to_stars(encode_cloud(stars, height=4, row_pad=5)), stars)


def test_star_cloud_accepts_bytes_and_uint8_array_data():
    """Deserialized bag messages (rosbags) carry data as a numpy uint8 array."""
    stars = random_stars(np.random.default_rng(7), 3)
    msg = stars_to_pointcloud2(1, 'st1', stars)
    strided = np.zeros(2 * len(msg.data), np.uint8)
    strided[::2] = np.frombuffer(bytes(msg.data), np.uint8)
    for data in (bytes(msg.data), np.frombuffer(bytes(msg.data), np.uint8), strided[::2]):
        assert_stars_equal(pointcloud2_to_stars(as_namespace(msg, data=data)), stars)


def _contract_cloud(m: int = 3, seed: int = 8) -> PointCloud2:
    return stars_to_pointcloud2(1, 'st1', random_stars(np.random.default_rng(seed), m))


def _with_field(msg: PointCloud2, name: str, **changes) -> SimpleNamespace:
    fields = []
    for f in msg.fields:
        if f.name == name:
            attrs = dict(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            attrs.update(changes)
            f = SimpleNamespace(**attrs)
        fields.append(f)
    return as_namespace(msg, fields=fields)


@pytest.mark.parametrize('name', ['x', 'y', 'z', 'cat_x', 'cat_y', 'cat_z'])
def test_star_cloud_rejects_missing_vector_field(name):
    msg = _contract_cloud()
    msg = as_namespace(msg, fields=[f for f in msg.fields if f.name != name])
    with pytest.raises(AdapterError, match=rf"^fields: missing required field\(s\) \['{name}'\]"):
        pointcloud2_to_stars(msg)


@pytest.mark.parametrize('name, datatype, match', [
    ('x', F32, r'fields\[x\].datatype: expected FLOAT64 \(8\), got FLOAT32 \(7\)'),
    ('cat_z', PointField.INT32, r'fields\[cat_z\].datatype: expected FLOAT64 \(8\), got INT32'),
    ('star_id', PointField.INT32, r'fields\[star_id\].datatype: expected UINT32 \(6\), got INT32'),
    ('magnitude', F64, r'fields\[magnitude\].datatype: expected FLOAT32 \(7\), got FLOAT64'),
    ('y', 42, r'fields\[y\].datatype: expected FLOAT64 \(8\), got unknown \(42\)'),
])
def test_star_cloud_rejects_wrong_datatype(name, datatype, match):
    with pytest.raises(AdapterError, match=match):
        pointcloud2_to_stars(_with_field(_contract_cloud(), name, datatype=datatype))


def test_star_cloud_rejects_count_other_than_one():
    with pytest.raises(AdapterError, match=r'fields\[z\].count: expected 1, got 3'):
        pointcloud2_to_stars(_with_field(_contract_cloud(), 'z', count=3))


def test_star_cloud_rejects_duplicate_field():
    msg = _contract_cloud()
    fields = list(msg.fields) + [PointField(name='cat_x', offset=0, datatype=F64, count=1)]
    with pytest.raises(AdapterError, match=r'fields\[cat_x\]: field appears more than once'):
        pointcloud2_to_stars(as_namespace(msg, fields=fields))


def test_star_cloud_rejects_non_string_field_name():
    msg = _contract_cloud()
    fields = list(msg.fields) + [SimpleNamespace(name=['x'], offset=0, datatype=F64, count=1)]
    with pytest.raises(AdapterError, match=r'fields\[8\].name: expected a string, got list'):
        pointcloud2_to_stars(as_namespace(msg, fields=fields))


def test_star_cloud_rejects_big_endian():
    with pytest.raises(AdapterError, match=r'is_bigendian: big-endian clouds are not supported'):
        pointcloud2_to_stars(as_namespace(_contract_cloud(), is_bigendian=True))
    with pytest.raises(AdapterError, match=r'is_bigendian: expected a bool, got int'):
        pointcloud2_to_stars(as_namespace(_contract_cloud(), is_bigendian=0))


def test_star_cloud_rejects_point_step_smaller_than_fields():
    msg = _contract_cloud(m=4)
    bad = as_namespace(msg, point_step=52, row_step=52 * 4, data=bytes(msg.data)[:52 * 4])
    with pytest.raises(AdapterError,
                       match=r'point_step: expected at least 56 \(extent of the fields\), got 52'):
        pointcloud2_to_stars(bad)


def test_star_cloud_rejects_overlapping_fields():
    with pytest.raises(AdapterError, match=r"fields\[y\].offset: field 'y' overlaps field 'x'"):
        pointcloud2_to_stars(_with_field(_contract_cloud(), 'y', offset=4))


@pytest.mark.parametrize('changes, match', [
    (dict(row_step=56 * 3 - 1),
     r'row_step: expected at least width \* point_step = 3 \* 56 = 168, got 167'),
    (dict(row_step=56 * 3 + 8),
     r'data: expected height \* row_step = 1 \* 176 = 176 bytes, got 168'),
    (dict(width=4), r'row_step: expected at least width \* point_step = 4 \* 56 = 224, got 168'),
    (dict(height=2), r'data: expected height \* row_step = 2 \* 168 = 336 bytes, got 168'),
    (dict(data=b'\x00' * 167), r'data: expected .* = 168 bytes, got 167'),
    (dict(data=b'\x00' * 169), r'data: expected .* = 168 bytes, got 169'),
    (dict(data=[0] * 168), r"data: expected bytes, array.array\('B'\) or a uint8 array, got list"),
    (dict(data=np.zeros(168, np.int8)), r'data: expected a 1-D uint8 array, got int8'),
    (dict(width=-1), r'width: expected an integer in \[0, 4294967295\], got -1'),
    (dict(point_step=56.0), r'point_step: expected an integer, got float'),
])
def test_star_cloud_rejects_inconsistent_sizes(changes, match):
    with pytest.raises(AdapterError, match=match):
        pointcloud2_to_stars(as_namespace(_contract_cloud(m=3), **changes))


def test_star_cloud_max_points_refused_before_decoding():
    msg = _contract_cloud(m=5)
    with pytest.raises(AdapterError, match=r'width: cloud of 1 x 5 = 5 points exceeds max_points'):
        pointcloud2_to_stars(msg, max_points=4)
    assert pointcloud2_to_stars(msg, max_points=5).count == 5
    # A huge claimed size with no data behind it: refused on max_points, nothing allocated.
    huge = as_namespace(msg, height=2**31, width=2**32 - 1, row_step=2**32 - 1, data=b'',
                        fields=None)
    with pytest.raises(AdapterError, match=r'exceeds max_points = 100'):
        pointcloud2_to_stars(huge, max_points=100)


def test_star_cloud_rejects_non_unit_and_non_finite_vectors():
    stars = random_stars(np.random.default_rng(9), 4)
    measured = stars.measured_unit.copy()
    measured[2] *= 1.0 + 3e-6
    bad = StarFrame(measured, stars.catalog_unit, stars.star_id, stars.magnitude)
    msg = encode_cloud(bad)
    with pytest.raises(AdapterError, match=r'x/y/z: not a unit vector in 1 point\(s\), '
                                           r'first at point 2: norm 1.000003'):
        pointcloud2_to_stars(msg)
    assert pointcloud2_to_stars(msg, unit_tolerance=1e-5).count == 4

    for value, word in ((np.nan, 'nan'), (np.inf, 'inf')):
        catalog = stars.catalog_unit.copy()
        catalog[1, 2] = value
        msg = encode_cloud(StarFrame(stars.measured_unit, catalog, stars.star_id, stars.magnitude))
        with pytest.raises(AdapterError, match=rf'cat_x/cat_y/cat_z: non-finite value in 1 '
                                               rf'point\(s\), first at point 1: .*{word}'):
            pointcloud2_to_stars(msg)


def test_star_cloud_magnitude_nan_is_valid_inf_is_not():
    stars = random_stars(np.random.default_rng(10), 4)
    mag = np.full(4, np.nan, np.float32)
    assert np.isnan(pointcloud2_to_stars(encode_cloud(
        StarFrame(stars.measured_unit, stars.catalog_unit, stars.star_id, mag))).magnitude).all()
    mag[3] = -np.inf
    msg = encode_cloud(StarFrame(stars.measured_unit, stars.catalog_unit, stars.star_id, mag))
    with pytest.raises(AdapterError, match=r'magnitude: infinite value at point 3'):
        pointcloud2_to_stars(msg)


def test_star_cloud_star_ids_zero_may_repeat_non_zero_may_not():
    stars = random_stars(np.random.default_rng(11), 6)
    ids = np.array([0, 17, 0, 0, 23, 0], np.uint32)
    ok = StarFrame(stars.measured_unit, stars.catalog_unit, ids, stars.magnitude)
    assert pointcloud2_to_stars(encode_cloud(ok)).star_id.tolist() == ids.tolist()
    ids = np.array([0, 17, 23, 17, 23, 5], np.uint32)
    msg = encode_cloud(StarFrame(stars.measured_unit, stars.catalog_unit, ids, stars.magnitude))
    with pytest.raises(AdapterError, match=r'star_id: non-zero id\(s\) \[17, 23\] appear more '
                                           r'than once'):
        pointcloud2_to_stars(msg)


def test_star_cloud_rejects_wrong_frame_and_bad_header():
    msg = _contract_cloud()
    with pytest.raises(AdapterError, match=r"header.frame_id: expected frame 'st2', got 'st1'"):
        pointcloud2_to_stars(msg, expected_frame_id='st2')
    with pytest.raises(AdapterError, match=r'^header: missing field'):
        pointcloud2_to_stars(SimpleNamespace(fields=msg.fields))


def test_star_cloud_writer_rejects_invalid_stars():
    stars = random_stars(np.random.default_rng(12), 3)
    with pytest.raises(AdapterError, match=r'stars.x/y/z: not a unit vector'):
        stars_to_pointcloud2(1, 'st1', StarFrame(2 * stars.measured_unit, stars.catalog_unit))
    ids = np.array([4, 4, 0], np.uint32)
    with pytest.raises(AdapterError, match=r'stars.star_id: non-zero id\(s\) \[4\]'):
        stars_to_pointcloud2(1, 'st1', StarFrame(stars.measured_unit, stars.catalog_unit, ids))
    with pytest.raises(AdapterError, match=r'stars: expected star arrays .*got ndarray'):
        stars_to_pointcloud2(1, 'st1', stars.measured_unit)
    with pytest.raises(AdapterError, match=r'frame_id: expected a non-empty frame name'):
        stars_to_pointcloud2(1, '', stars)


# ------------------------------------------------- star cloud fast paths (same behaviour)

def _fields_ns(msg: PointCloud2, **changes_by_name) -> list[SimpleNamespace]:
    out = []
    for f in msg.fields:
        attrs = dict(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
        attrs.update(changes_by_name.get(f.name, {}))
        out.append(SimpleNamespace(**attrs))
    return out


@pytest.mark.parametrize('changes, match', [
    (dict(y=dict(offset=4)), r"^fields\[y\].offset: field 'y' overlaps field 'x'"),
    (dict(y=dict(offset=8.0)), r'^fields\[y\].offset: expected an integer, got float'),
    (dict(z=dict(count=True)), r'^fields\[z\].count: expected an integer, got bool'),
    (dict(z=dict(count=2)), r'^fields\[z\].count: expected 1, got 2'),
    (dict(cat_x=dict(datatype=np.float64(8))), r'^fields\[cat_x\].datatype: expected an integer'),
    (dict(star_id=dict(datatype=F32)), r'^fields\[star_id\].datatype: expected UINT32 \(6\)'),
    (dict(magnitude=dict(name=b'magnitude')), r'^fields\[7\].name: expected a string'),
    (dict(cat_z=dict(name='cat_y')), r'^fields\[cat_y\]: field appears more than once'),
    (dict(cat_z=dict(name='extra')), r"^fields: missing required field\(s\) \['cat_z'\]"),
])
def test_star_cloud_cached_layout_still_rejects_later_malformed_messages(changes, match):
    """A layout decoded once is cached; a later message that differs in any field attribute
    (value or type) is validated in full and gets the error it always got."""
    msg = _contract_cloud(m=4)
    good = as_namespace(msg, fields=_fields_ns(msg))
    first = pointcloud2_to_stars(good)
    with pytest.raises(AdapterError, match=match):
        pointcloud2_to_stars(as_namespace(msg, fields=_fields_ns(msg, **changes)))
    assert_stars_equal(pointcloud2_to_stars(good), first)  # and the cached layout still works


def test_star_cloud_cached_layout_keyed_by_point_step_and_values():
    msg = _contract_cloud(m=4)
    pointcloud2_to_stars(msg)
    with pytest.raises(AdapterError, match=r'^point_step: expected at least 56 \(extent'):
        pointcloud2_to_stars(as_namespace(msg, point_step=52, row_step=52 * 4,
                                          data=bytes(msg.data)[:52 * 4]))
    # non-plain integer types (numpy ints) are accepted as before, through the general path
    numpy_ints = [SimpleNamespace(name=f.name, offset=np.uint32(f.offset),
                                  datatype=np.uint8(f.datatype), count=np.int64(f.count))
                  for f in msg.fields]
    assert_stars_equal(pointcloud2_to_stars(as_namespace(msg, fields=numpy_ints)),
                       pointcloud2_to_stars(msg))


def test_star_cloud_layout_cache_is_bounded_and_stays_correct():
    stars = random_stars(np.random.default_rng(17), 3)
    for pad in range(star_cloud._LAYOUT_CACHE_MAX + 10):
        msg = encode_cloud(stars, point_step=56 + pad)
        assert_stars_equal(pointcloud2_to_stars(msg), stars)
        assert len(star_cloud._LAYOUT_CACHE) <= star_cloud._LAYOUT_CACHE_MAX


def test_star_cloud_decoded_arrays_are_fresh_c_contiguous_copies():
    """Read-only zero-copy data (the bag reader's memoryview) gives writeable arrays of their
    own, in both the contract layout and a layout whose vectors are not consecutive."""
    stars = random_stars(np.random.default_rng(18), 5)
    scattered = {'x': (0, F64), 'cat_x': (8, F64), 'y': (16, F64), 'cat_y': (24, F64),
                 'z': (32, F64), 'cat_z': (40, F64), 'star_id': (48, U32), 'magnitude': (52, F32)}
    for msg in (stars_to_pointcloud2(1, 'st1', stars), encode_cloud(stars, scattered)):
        raw = bytes(msg.data)
        back = pointcloud2_to_stars(as_namespace(msg, data=memoryview(raw)))
        assert_stars_equal(back, stars)
        for a in (back.measured_unit, back.catalog_unit, back.star_id, back.magnitude):
            assert a.flags.c_contiguous and a.flags.writeable
            assert not np.shares_memory(a, np.frombuffer(raw, np.uint8))


def test_star_cloud_signalling_nan_rejected_without_warning():
    msg = _contract_cloud(m=3)
    raw = bytearray(msg.data)
    raw[56 + 8:56 + 16] = np.array([0x7FF0000000000001], '<u8').tobytes()  # point 1, y
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        with pytest.raises(AdapterError, match=r'^x/y/z: non-finite value in 1 point\(s\), '
                                               r'first at point 1'):
            pointcloud2_to_stars(as_namespace(msg, data=bytes(raw)))


def test_star_value_check_agrees_with_the_contract_definition():
    """``_check_stars`` (one vectorised pass per array) accepts exactly what the contract's
    definition accepts — every vector finite with ``| np.linalg.norm(v) - 1 | <= tol``, no
    infinite magnitude, no repeated non-zero id — on data near the tolerance, duplicate ids and
    infinite magnitudes included, and names the reason when it refuses."""
    rng = np.random.default_rng(19)
    tol = star_cloud.STAR_UNIT_TOLERANCE
    outcomes = set()
    for k in range(400):
        m = int(rng.integers(0, 9))
        v = random_unit(rng, 2 * m).reshape(2, m, 3)
        v *= 1.0 + rng.uniform(-1.5 * tol, 1.5 * tol, size=(2, m, 1))
        ids = rng.integers(0, 12, size=m).astype(np.uint32)
        mag = rng.uniform(0.0, 6.0, size=m).astype(np.float32)
        if m and k % 7 == 0:
            mag[0] = np.inf
        known = ids[ids != 0].tolist()
        expected = (bool(np.all(np.abs(np.linalg.norm(v, axis=2) - 1.0) <= tol))
                    and not np.isinf(mag).any() and len(set(known)) == len(known))
        try:
            star_cloud._check_stars(np.ascontiguousarray(v[0]), np.ascontiguousarray(v[1]),
                                    ids, mag, tol, prefix='')
            accepted = True
        except AdapterError as exc:
            accepted = False
            assert exc.reason in (AdapterReason.NON_UNIT_VECTOR, AdapterReason.NON_FINITE_VALUE,
                                  AdapterReason.DUPLICATE_STAR_ID)
        assert accepted == expected
        outcomes.add(accepted)
    assert outcomes == {True, False}


def test_quaternion_reader_unit_check_matches_validate_unit_quat():
    rng = np.random.default_rng(20)
    outcomes = set()
    for _ in range(500):
        q = rng.normal(size=4)
        q *= (1.0 + rng.uniform(-2e-6, 2e-6)) / np.linalg.norm(q)
        try:
            validate_unit_quat(q)
            expected = True
        except ValueError:
            expected = False
        try:
            _, back = quaternion_stamped_to_numpy(_quat_msg(*q.tolist()))
            assert back.tobytes() == q.tobytes()
            got = True
        except AdapterError as err:
            assert err.field == 'quaternion' and 'not unit' in err.problem
            got = False
        assert got == expected
        outcomes.add(got)
    assert outcomes == {True, False}


# ------------------------------------------------------------------------- ellipsoid

def _random_spd(rng: np.random.Generator, scale: float = 1e-8) -> np.ndarray:
    a = rng.normal(size=(3, 3))
    p = scale * (a @ a.T + 0.1 * np.eye(3))
    return 0.5 * (p + p.T)


def test_ellipsoid_round_trip_bit_exact_and_layout():
    rng = np.random.default_rng(13)
    for _ in range(20):
        p = _random_spd(rng, scale=10.0 ** rng.uniform(-12, 0))
        msg = numpy_to_ellipsoid(p)
        assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
            ('rows', 3, 9), ('cols', 3, 3)]
        assert msg.layout.data_offset == 0
        assert list(msg.data) == p.ravel().tolist()  # row-major
        back = ellipsoid_to_numpy(msg)
        assert back.shape == (3, 3) and back.tobytes() == p.tobytes()


def test_ellipsoid_row_major_order():
    p = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.25], [0.5, 0.25, 2.0]])
    p[0, 2], p[2, 0] = 0.5, 0.5
    msg = numpy_to_ellipsoid(p)
    assert list(msg.data)[1:3] == [1.0, 0.5]  # P[0, 1], P[0, 2]
    assert list(msg.data)[5] == 0.25  # P[1, 2]


def _ellipsoid_ns(data=None, dims=None, data_offset=0):
    if dims is None:
        dims = [('rows', 3, 9), ('cols', 3, 3)]
    return SimpleNamespace(
        layout=SimpleNamespace(
            dim=[SimpleNamespace(label=a, size=b, stride=c) for a, b, c in dims],
            data_offset=data_offset),
        data=list(np.eye(3).ravel()) if data is None else data)


@pytest.mark.parametrize('kwargs, match', [
    (dict(dims=[('rows', 3, 9)]), r'layout.dim: expected 2 dimensions \(rows, cols\), got 1'),
    (dict(dims=[('cols', 3, 3), ('rows', 3, 9)]),
     r"layout.dim\[0\]: expected label 'rows' size 3 stride 9, got label 'cols' size 3 stride 3"),
    (dict(dims=[('rows', 3, 9), ('cols', 3, 1)]),
     r"layout.dim\[1\]: expected label 'cols' size 3 stride 3, got label 'cols' size 3 stride 1"),
    (dict(dims=[('rows', 9, 9), ('cols', 1, 1)]),
     r"layout.dim\[0\]: expected label 'rows' size 3"),
    (dict(data_offset=1), r'layout.data_offset: expected 0, got 1'),
    (dict(data=[1.0] * 8), r'data: expected 9 values \(3 x 3 row-major\), got shape \(8,\)'),
    (dict(data=['a'] * 9), r'data: expected 9 floats, got list'),
    (dict(data=[1.0, 0, 0, 0, math.nan, 0, 0, 0, 1]), r'data: non-finite entry'),
    (dict(data=[1.0, 0.1, 0, 0, 1, 0, 0, 0, 1]), r'data: not symmetric: max\|P - P\^T\| = 0.1'),
    (dict(data=[1.0, 0, 0, 0, -1, 0, 0, 0, 1]),
     r'data: not positive definite \(Cholesky failed\), eigenvalues \[-1.0, 1.0, 1.0\]'),
    (dict(data=[0.0] * 9), r'data: not positive definite'),
])
def test_ellipsoid_reader_rejects(kwargs, match):
    with pytest.raises(AdapterError, match=match):
        ellipsoid_to_numpy(_ellipsoid_ns(**kwargs))


def test_ellipsoid_symmetry_tolerance_is_relative():
    p = _random_spd(np.random.default_rng(14), scale=1e-10)
    q = p.copy()
    q[0, 1] += 1e-12 * np.max(np.abs(p))  # relative asymmetry 1e-12: accepted
    assert ellipsoid_to_numpy(_ellipsoid_ns(data=q.ravel().tolist())).tobytes() == q.tobytes()
    q[0, 1] += 1e-6 * np.max(np.abs(p))
    with pytest.raises(AdapterError, match='not symmetric'):
        ellipsoid_to_numpy(_ellipsoid_ns(data=q.ravel().tolist()))


@pytest.mark.parametrize('p, match', [
    (np.eye(2), r'p_rad2: expected shape \(3, 3\), got \(2, 2\)'),
    (np.ones(9), r'p_rad2: expected shape \(3, 3\), got \(9,\)'),
    ('abc', r'p_rad2: expected a \(3, 3\) float matrix, got str'),
    (np.diag([1.0, 1.0, 0.0]), r'p_rad2: not positive definite'),
    (np.diag([1.0, 1.0, math.inf]), r'p_rad2: non-finite entry'),
])
def test_ellipsoid_writer_rejects(p, match):
    with pytest.raises(AdapterError, match=match):
        numpy_to_ellipsoid(p)


def test_attitude_covariance_round_trip_bit_exact_in_the_ellipsoid_layout():
    """``/alignment/attitude_covariance`` has the ellipsoid's layout (contract) and the same
    message for the same matrix."""
    rng = np.random.default_rng(15)
    for _ in range(20):
        c = _random_spd(rng, scale=10.0 ** rng.uniform(-14, -6))
        msg = numpy_to_attitude_covariance(c)
        assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
            ('rows', 3, 9), ('cols', 3, 3)]
        assert msg.layout.data_offset == 0
        assert list(msg.data) == c.ravel().tolist()  # row-major
        assert msg == numpy_to_ellipsoid(c)
        back = attitude_covariance_to_numpy(msg)
        assert back.shape == (3, 3) and back.tobytes() == c.tobytes()


@pytest.mark.parametrize('c, match', [
    (np.eye(2), r'c_rad2: expected shape \(3, 3\), got \(2, 2\)'),
    (np.diag([1.0, 1.0, 0.0]), r'c_rad2: not positive definite'),
    (np.diag([1.0, math.nan, 1.0]), r'c_rad2: non-finite entry'),
    (np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), r'c_rad2: not symmetric'),
])
def test_attitude_covariance_writer_rejects(c, match):
    with pytest.raises(AdapterError, match=match):
        numpy_to_attitude_covariance(c)


def test_attitude_covariance_reader_rejects_what_the_ellipsoid_reader_rejects():
    with pytest.raises(AdapterError, match=r'data: not positive definite'):
        attitude_covariance_to_numpy(_ellipsoid_ns(data=[1.0, 0, 0, 0, -1, 0, 0, 0, 1]))
    with pytest.raises(AdapterError, match=r'layout.data_offset: expected 0, got 1'):
        attitude_covariance_to_numpy(_ellipsoid_ns(data_offset=1))


# ----------------------------------------------------------------------- diagnostics

@pytest.mark.parametrize('value, text', [
    (True, 'true'), (False, 'false'), (np.bool_(True), 'true'),
    (3, '3'), (np.uint32(7), '7'), (-2**40, '-1099511627776'),
    (0.1, '0.1'), (1e-300, '1e-300'), (np.float32(0.5), '0.5'), (np.float64(2.0), '2.0'),
    (math.nan, 'nan'), (-math.inf, '-inf'),
    ('st1-st2', 'st1-st2'),
    ([1, 2.5, 'a'], '[1, 2.5, a]'), ((0.25,), '[0.25]'), (np.array([[1.0, 2.0]]), '[[1.0, 2.0]]'),
])
def test_format_diagnostic_value(value, text):
    assert format_diagnostic_value(value) == text


def test_format_diagnostic_value_floats_round_trip_bit_exact():
    rng = np.random.default_rng(15)
    for x in np.concatenate([rng.normal(size=50) * 10.0 ** rng.integers(-20, 20, size=50),
                             [5e-324, 1.7976931348623157e308, -0.0]]):
        assert float(format_diagnostic_value(x)) == x
        assert math.copysign(1.0, float(format_diagnostic_value(x))) == math.copysign(1.0, x)


@pytest.mark.parametrize('value', [None, {'a': 1}, object(), b'raw'])
def test_format_diagnostic_value_rejects_ambiguous_types(value):
    with pytest.raises(AdapterError, match=r'value: unsupported value type'):
        format_diagnostic_value(value)


def test_diagnostics_round_trip():
    values = {'pairs_used': 12, 'misalignment_arcsec': 1.2345678901234567, 'consistent': True,
              'rotvec_rad': np.array([1e-6, -2e-6, 3e-7])}
    status = numpy_to_diagnostic_status('alignment: st1-st2', 1, 'few pairs', 'st1-st2', values)
    assert status.level == DiagnosticStatus.WARN
    assert [kv.key for kv in status.values] == list(values)  # order kept
    ok = numpy_to_diagnostic_status('alignment: st1-st3', DiagnosticStatus.OK, 'ok', 'st1-st3', {})
    msg = make_diagnostic_array(42 * NS + 1, [status, ok])
    assert diagnostic_array_stamp_ns(msg) == 42 * NS + 1
    dicts = diagnostic_array_to_dicts(msg)
    assert dicts == [
        {'name': 'alignment: st1-st2', 'level': 1, 'message': 'few pairs',
         'hardware_id': 'st1-st2',
         'values': {'pairs_used': '12', 'misalignment_arcsec': '1.2345678901234567',
                    'consistent': 'true', 'rotvec_rad': '[1e-06, -2e-06, 3e-07]'}},
        {'name': 'alignment: st1-st3', 'level': 0, 'message': 'ok', 'hardware_id': 'st1-st3',
         'values': {}},
    ]
    assert float(dicts[0]['values']['misalignment_arcsec']) == values['misalignment_arcsec']


def test_diagnostics_formatting_is_deterministic():
    values = {'a': 0.1 + 0.2, 'b': [np.float32(0.1)], 'c': np.int64(5)}
    one = numpy_to_diagnostic_status('n', 0, 'm', 'h', values)
    two = numpy_to_diagnostic_status('n', 0, 'm', 'h', dict(values))
    assert one == two  # (CDR bytes are not compared: their padding is not initialised)
    assert [kv.value for kv in one.values] == ['0.30000000000000004', '[0.10000000149011612]', '5']


@pytest.mark.parametrize('args, match', [
    (('', 0, 'm', 'h', {}), r'name: expected a non-empty status name'),
    (('n', 4, 'm', 'h', {}), r"level: expected one of \{0: 'OK', 1: 'WARN', 2: 'ERROR', 3: "),
    (('n', b'\x00\x01', 'm', 'h', {}), r"level: expected one byte, got b'\\x00\\x01'"),
    (('n', 1.0, 'm', 'h', {}), r'level: expected an integer, got float'),
    (('n', 0, 3, 'h', {}), r'message: expected a string, got int'),
    (('n', 0, 'm', None, {}), r'hardware_id: expected a string, got NoneType'),
    (('n', 0, 'm', 'h', [('a', 1)]), r'values: expected a mapping, got list'),
    (('n', 0, 'm', 'h', {'': 1}), r"values: expected non-empty string keys, got ''"),
    (('n', 0, 'm', 'h', {3: 1}), r'values: expected non-empty string keys, got 3'),
    (('n', 0, 'm', 'h', {'k': None}), r'values\[k\]: unsupported value type NoneType'),
    (('n', 0, 'm', 'h', {'k': [1, None]}), r'values\[k\]\[1\]: unsupported value type NoneType'),
])
def test_diagnostic_status_writer_rejects(args, match):
    with pytest.raises(AdapterError, match=match):
        numpy_to_diagnostic_status(*args)


def test_diagnostic_array_reader_rejects():
    status = DiagnosticStatus(level=b'\x02', name='n', message='m', hardware_id='h',
                              values=[KeyValue(key='k', value='1'), KeyValue(key='k', value='2')])
    msg = DiagnosticArray(header=Header(stamp=Time(sec=1)), status=[status])
    with pytest.raises(AdapterError, match=r"status\[0\].values\[1\].key: duplicate key 'k'"):
        diagnostic_array_to_dicts(msg)
    bad_level = SimpleNamespace(header=msg.header, status=[SimpleNamespace(
        level=9, name='n', message='m', hardware_id='h', values=[])])
    with pytest.raises(AdapterError, match=r'status\[0\].level: expected one of'):
        diagnostic_array_to_dicts(bad_level)
    with pytest.raises(AdapterError, match=r'status\[0\].name: missing field'):
        diagnostic_array_to_dicts(SimpleNamespace(header=msg.header, status=[object()]))
    with pytest.raises(AdapterError, match=r'statuses\[0\]: expected a DiagnosticStatus'):
        make_diagnostic_array(0, [{'name': 'n'}])


def test_diagnostic_array_reader_accepts_integer_levels():
    """Bag readers (rosbags) give the ``byte`` level as an int."""
    msg = SimpleNamespace(header=Header(stamp=Time(sec=2, nanosec=3)), status=[SimpleNamespace(
        level=2, name='n', message='m', hardware_id='h', values=[
            SimpleNamespace(key='a', value='1')])])
    assert diagnostic_array_to_dicts(msg) == [
        {'name': 'n', 'level': 2, 'message': 'm', 'hardware_id': 'h', 'values': {'a': '1'}}]


# --------------------------------------------------------------- wire serialization

def test_messages_survive_rclpy_serialization():
    """The writers build well-formed messages: CDR round trip, then the readers accept them."""
    rng = np.random.default_rng(16)
    stars = random_stars(rng, 9)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    p = _random_spd(rng)
    status = numpy_to_diagnostic_status('alignment: st1-st2', 0, 'ok', 'st1-st2',
                                        {'pairs_used': 3, 'frames': 1, 'theta': [1e-6, 0.0, 2.0]})
    cases = [
        (numpy_to_quaternion_stamped(7 * NS + 8, q, 'icrf'), QuaternionStamped),
        (stars_to_pointcloud2(7 * NS + 8, 'st1', stars), PointCloud2),
        (numpy_to_ellipsoid(p), Float64MultiArray),
        (make_diagnostic_array(7 * NS + 8, [status]), DiagnosticArray),
    ]
    back = {}
    for msg, msg_type in cases:
        raw = serialize_message(msg)
        again = deserialize_message(raw, msg_type)
        assert again == msg
        back[msg_type] = again
    assert quaternion_stamped_to_numpy(back[QuaternionStamped], 'icrf')[1].tobytes() == q.tobytes()
    assert_stars_equal(pointcloud2_to_stars(back[PointCloud2], 'st1'), stars)
    assert ellipsoid_to_numpy(back[Float64MultiArray]).tobytes() == p.tobytes()
    assert diagnostic_array_to_dicts(back[DiagnosticArray])[0]['values'] == {
        'pairs_used': '3', 'frames': '1', 'theta': '[1e-06, 0.0, 2.0]'}
