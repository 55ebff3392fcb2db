"""Property tests of the stars-cloud reader: odd but valid clouds decode exactly; anything
else (random bytes, random layouts) raises AdapterError and nothing else."""

from __future__ import annotations

from types import SimpleNamespace

from hypothesis import given, settings, strategies as st
import numpy as np
from sensor_msgs.msg import PointField
from test_msg_adapters import assert_stars_equal, encode_cloud, NP_TYPES

from startracker_align.core.types import StarFrame
from msg_adapters import AdapterError, pointcloud2_to_stars, stamp_ns_to_time
from msg_adapters.star_cloud import STAR_UNIT_TOLERANCE

F64, U32, F32 = PointField.FLOAT64, PointField.UINT32, PointField.FLOAT32
REQUIRED = ['x', 'y', 'z', 'cat_x', 'cat_y', 'cat_z']
EXPECTED = {**{n: F64 for n in REQUIRED}, 'star_id': U32, 'magnitude': F32}
ALL_DATATYPES = [PointField.INT8, PointField.UINT8, PointField.INT16, PointField.UINT16,
                 PointField.INT32, PointField.UINT32, PointField.FLOAT32, PointField.FLOAT64]


def check_decoded(stars: StarFrame, n_points: int) -> None:
    """What a successful decode guarantees (the contract's value rules)."""
    assert stars.count == n_points
    for v in (stars.measured_unit, stars.catalog_unit):
        assert v.shape == (n_points, 3) and v.dtype == np.float64
        assert np.isfinite(v).all()
        assert (np.abs(np.linalg.norm(v, axis=1) - 1.0) <= STAR_UNIT_TOLERANCE).all()
    assert not np.isinf(stars.magnitude).any()
    known = stars.star_id[stars.star_id != 0]
    assert np.unique(known).size == known.size


def decode_or_adapter_error(msg) -> StarFrame | None:
    try:
        return pointcloud2_to_stars(msg)
    except AdapterError:
        return None


@st.composite
def odd_valid_clouds(draw):
    """A valid cloud in a random layout, with the StarFrame it encodes."""
    m_rows = draw(st.integers(0, 4))
    width = draw(st.integers(0, 5))
    m = m_rows * width
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2, m, 3))
    v /= np.linalg.norm(v, axis=2, keepdims=True)
    ids = rng.permutation(np.arange(1, 1000, dtype=np.uint32))[:m]
    ids[rng.random(m) < 0.4] = 0
    mag = rng.uniform(-2, 8, size=m).astype(np.float32)
    mag[rng.random(m) < 0.3] = np.nan
    names = list(REQUIRED)
    with_id = draw(st.booleans())
    with_mag = draw(st.booleans())
    names += ['star_id'] * with_id + ['magnitude'] * with_mag
    extras = draw(st.lists(st.sampled_from(['intensity', 'ring', 'rgb', 't']), unique=True,
                           max_size=3))
    names += extras
    order = draw(st.permutations(names))
    layout = {}
    offset = 0
    for name in order:  # packed in a random order with random gaps
        offset += draw(st.integers(0, 3))
        datatype = EXPECTED.get(name) or draw(st.sampled_from([F32, PointField.UINT8,
                                                              PointField.INT16]))
        layout[name] = (offset, datatype)
        offset += np.dtype(NP_TYPES[datatype]).itemsize
    point_step = offset + draw(st.integers(0, 9))
    stars = StarFrame(v[0], v[1], ids if with_id else np.zeros(m, np.uint32),
                      mag if with_mag else np.full(m, np.nan, np.float32))
    msg = encode_cloud(stars, layout, point_step=point_step, height=max(m_rows, 1) if m else 1,
                       row_pad=draw(st.integers(0, 7)) if m else 0,
                       extra_field_order=draw(st.permutations(list(layout))))
    if m == 0 and m_rows == 0:  # an empty cloud of height 0 is valid too
        msg.height = 0
        msg.row_step = 0
    return msg, stars


@settings(max_examples=150)
@given(odd_valid_clouds())
def test_odd_but_valid_clouds_decode_exactly(case):
    msg, stars = case
    back = pointcloud2_to_stars(msg)
    assert_stars_equal(back, stars)
    check_decoded(back, stars.count)


@st.composite
def random_clouds(draw):
    """Clouds with random sizes, random fields and random bytes: mostly garbage."""
    height = draw(st.integers(0, 3))
    width = draw(st.integers(0, 6))
    point_step = draw(st.integers(0, 80))
    row_step = draw(st.one_of(st.just(width * point_step), st.integers(0, 500)))
    exact = draw(st.booleans())
    n_bytes = height * row_step if exact else draw(st.integers(0, 600))
    data = draw(st.binary(min_size=n_bytes, max_size=n_bytes))
    names = draw(st.lists(st.sampled_from(REQUIRED + ['star_id', 'magnitude', 'other']),
                          max_size=10))
    if draw(st.booleans()):
        names = REQUIRED + names
    fields = [SimpleNamespace(
        name=name,
        offset=draw(st.integers(0, 90)),
        datatype=draw(st.one_of(st.just(EXPECTED.get(name, F64)), st.sampled_from(ALL_DATATYPES),
                                st.integers(0, 255))),
        count=draw(st.sampled_from([1, 1, 1, 0, 2]))) for name in names]
    return SimpleNamespace(
        header=SimpleNamespace(stamp=stamp_ns_to_time(draw(st.integers(0, 10**12))),
                               frame_id='st1'),
        height=height, width=width, fields=fields,
        is_bigendian=draw(st.sampled_from([False, False, True])),
        point_step=point_step, row_step=row_step, data=data, is_dense=True)


@settings(max_examples=300)
@given(random_clouds())
def test_random_clouds_raise_only_adapter_error(msg):
    stars = decode_or_adapter_error(msg)
    if stars is not None:
        check_decoded(stars, msg.height * msg.width)


@settings(max_examples=200)
@given(st.integers(0, 6).flatmap(lambda m: st.tuples(
    st.just(m), st.binary(min_size=56 * m, max_size=56 * m))))
def test_random_bytes_in_contract_layout_raise_only_adapter_error(case):
    m, data = case
    stars = StarFrame(np.tile([0.0, 0.0, 1.0], (m, 1)), np.tile([0.0, 0.0, 1.0], (m, 1)))
    msg = encode_cloud(stars)
    msg.data = data
    decoded = decode_or_adapter_error(msg)
    if decoded is not None:
        check_decoded(decoded, m)


@settings(max_examples=100)
@given(st.integers(0, 6).flatmap(lambda m: st.tuples(
    st.just(m), st.lists(st.floats(width=64, allow_nan=True, allow_infinity=True),
                         min_size=6 * m, max_size=6 * m))))
def test_arbitrary_floats_in_vector_fields(case):
    """Any float64 (NaN, Inf, subnormal, huge) in x..cat_z: decoded only if unit and finite."""
    m, values = case
    base = StarFrame(np.tile([1.0, 0.0, 0.0], (m, 1)), np.tile([1.0, 0.0, 0.0], (m, 1)))
    msg = encode_cloud(base)
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8).copy()
    points = raw.view(np.dtype({'names': REQUIRED, 'formats': ['<f8'] * 6,
                                'offsets': [0, 8, 16, 24, 32, 40], 'itemsize': 56}))
    vals = np.array(values, dtype=np.float64).reshape(m, 6)
    for j, name in enumerate(REQUIRED):
        points[name] = vals[:, j]
    msg.data = raw.tobytes()
    decoded = decode_or_adapter_error(msg)
    with np.errstate(over='ignore', invalid='ignore'):
        valid = (np.isfinite(vals).all(axis=1)
                 & (np.abs(np.linalg.norm(vals[:, :3], axis=1) - 1) <= STAR_UNIT_TOLERANCE)
                 & (np.abs(np.linalg.norm(vals[:, 3:], axis=1) - 1) <= STAR_UNIT_TOLERANCE))
    assert (decoded is not None) == bool(valid.all())
