"""The compiled one-step reader ``msg_adapters._wire_c`` (kernel ``wire_c``) against the Python
readers of ``msg_adapters.wire``, its reference.

The rule under test: with the compiled reader active, every public reader
(:func:`quaternion_stamped_from_cdr`, :func:`stars_from_cdr` and the batch forms) returns
exactly what it returns under ``kernels.reference_only('wire_c')`` -- the same ``None`` or the
same values bit for bit (tolerances 0: dtypes, shapes, bytes, C-contiguity) -- on valid messages,
at the edge of the unit tests ulp by ulp, on every truncation and on random byte flips; and the
C functions themselves never raise on any byte string and accept only what the Python reader
accepts (the random valid messages of the common case are read by the C itself, not only by its
fallback).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

pytest.importorskip('rclpy')

from rclpy.serialization import serialize_message  # noqa: E402

from msg_adapters import (  # noqa: E402
    StarArrays,
    numpy_to_quaternion_stamped,
    stars_to_pointcloud2,
)
from msg_adapters._common import CONTRACT_UNIT_TOLERANCE  # noqa: E402
from msg_adapters.batch import NORM_MARGIN  # noqa: E402
from msg_adapters.wire import (  # noqa: E402
    _new_stars,
    quaternion_stamped_batch_cdr,
    quaternion_stamped_from_cdr,
    stars_batch_cdr,
    stars_from_cdr,
)
import startracker_align.feed  # noqa: E402,F401  (installs the kernel switch of the wire reader)
from startracker_align.core import kernels  # noqa: E402

TOL = CONTRACT_UNIT_TOLERANCE
LIMIT = TOL - NORM_MARGIN            # what the readers accept: | ||v|| - 1 | <= LIMIT
MAX_POINTS = 100
INSIDE = 0.9 * TOL
ULP = np.spacing(1.0)
FRAMES = ['icrf', 'st1', 'st2', 'a', 'x' * 37, 'ünï-cödé', 'trk 9']

pytestmark = pytest.mark.skipif(
    os.environ.get(kernels.ENV_VAR, '').strip().lower() == 'reference',
    reason=f'{kernels.ENV_VAR}=reference selects the Python readers')


def wire_c() -> Any:
    module = kernels.get('wire_c')
    assert module is not None, kernels.status()['wire_c']
    return module


# -- comparison, bit for bit ------------------------------------------------------------------
def same(a: Any, b: Any) -> bool:
    """``a`` and ``b`` identical: None, ints of the same type, arrays of the same dtype, shape
    and bytes (both C-contiguous), records field by field, sequences item by item."""
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.flags.c_contiguous and b.flags.c_contiguous
                and a.tobytes() == b.tobytes())
    if isinstance(a, StarArrays):
        return isinstance(b, StarArrays) and all(
            same(getattr(a, n), getattr(b, n))
            for n in ('measured_unit', 'catalog_unit', 'star_id', 'magnitude'))
    if isinstance(a, (tuple, list)):
        return (type(a) is type(b) and len(a) == len(b)
                and all(same(x, y) for x, y in zip(a, b)))
    return type(a) is type(b) and a == b


def reference(fn: Any, *args: Any) -> Any:
    with kernels.reference_only('wire_c'):
        return fn(*args)


def check_attitude(raw: Any, frame: str = 'icrf') -> Any:
    """The public single reader compiled == reference; returns the value."""
    value = quaternion_stamped_from_cdr(raw, frame)
    assert same(value, reference(quaternion_stamped_from_cdr, raw, frame))
    return value


def check_cloud(raw: Any, frame: str, max_points: int | None = MAX_POINTS) -> Any:
    value = stars_from_cdr(raw, frame, max_points)
    assert same(value, reference(stars_from_cdr, raw, frame, max_points))
    return value


def check_attitude_batch(raws: list[Any], frame: str = 'icrf') -> list[Any]:
    values = quaternion_stamped_batch_cdr(raws, frame)
    assert same(values, reference(quaternion_stamped_batch_cdr, raws, frame))
    return values


def check_cloud_batch(raws: list[Any], frame: str, max_points: int | None = MAX_POINTS
                      ) -> list[Any]:
    values = stars_batch_cdr(raws, frame, max_points)
    assert same(values, reference(stars_batch_cdr, raws, frame, max_points))
    return values


def c_attitude(raw: Any, frame: str = 'icrf', tol: float = TOL) -> int | None:
    """The C single reader alone (no fallback)."""
    stamp: int | None = wire_c().quaternion(raw, frame.encode() + b'\0', tol - NORM_MARGIN,
                                            np.empty(4))
    return stamp


def c_cloud(raw: Any, frame: str, max_points: int = MAX_POINTS, tol: float = TOL) -> Any:
    return wire_c().stars(raw, frame.encode() + b'\0', max_points, tol - NORM_MARGIN,
                          _new_stars)


# -- messages ---------------------------------------------------------------------------------
def unit_vectors(rng: np.random.Generator, m: int, off: float = INSIDE) -> np.ndarray:
    """``(m, 3)`` unit vectors scaled by ``1 + U(-off, off)``."""
    v = rng.standard_normal((m, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * (1.0 + rng.uniform(-off, off, m))[:, None]


def attitude_bytes(stamp_ns: int, q: Any, frame: str = 'icrf') -> bytes:
    msg = numpy_to_quaternion_stamped(stamp_ns, [0.0, 0.0, 0.0, 1.0], frame)
    msg.quaternion.x, msg.quaternion.y, msg.quaternion.z, msg.quaternion.w = map(float, q)
    return bytes(serialize_message(msg))


def cloud_bytes(stamp_ns: int, frame: str, measured: np.ndarray, catalog: np.ndarray,
                star_id: np.ndarray, magnitude: np.ndarray) -> bytes:
    """The contract cloud as ``stars_to_pointcloud2`` writes it (its checks with TOL)."""
    stars = StarArrays(np.ascontiguousarray(measured), np.ascontiguousarray(catalog),
                       star_id.astype(np.uint32), magnitude.astype(np.float32))
    return bytes(serialize_message(stars_to_pointcloud2(stamp_ns, frame, stars)))


def random_cloud(rng: np.random.Generator, m: int, frame: str) -> bytes:
    ids = rng.choice(2**32 - 1, size=m, replace=False).astype(np.uint32) + 1
    ids[rng.random(m) < 0.3] = 0                        # 0 (unknown) may repeat
    mags = rng.uniform(-2, 12, m).astype(np.float32)
    mags[rng.random(m) < 0.3] = np.nan                  # NaN = unknown
    stamp = int(rng.integers(0, 2**31)) * 10**9 + int(rng.integers(0, 10**9))
    return cloud_bytes(stamp, frame, unit_vectors(rng, m), unit_vectors(rng, m), ids, mags)


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q) * (1.0 + rng.uniform(-INSIDE, INSIDE))


# -- the install -------------------------------------------------------------------------------
def test_the_compiled_reader_is_built_and_active_in_this_install() -> None:
    assert kernels.get('wire_c') is not None, kernels.status()['wire_c']
    assert kernels.status()['wire_c'] == 'compiled'
    assert kernels.get('wire_c').__name__ == 'msg_adapters._wire_c'


def test_the_switch_selects_the_compiled_or_the_python_batch_path() -> None:
    # the two paths are told apart by their arrays: the Python batch reader returns row slices
    # of arrays shared by the batch, the compiled one arrays of each cloud's own
    rng = np.random.default_rng(1)
    raws = [random_cloud(rng, 5, 'st1'), random_cloud(rng, 7, 'st1')]
    compiled = stars_batch_cdr(raws, 'st1', MAX_POINTS)
    with kernels.reference_only('wire_c'):
        assert kernels.get('wire_c') is None
        python = stars_batch_cdr(raws, 'st1', MAX_POINTS)
    assert all(v[1].measured_unit.base is None for v in compiled)
    assert all(v[1].measured_unit.base is not None for v in python)
    assert same(compiled, python)


def test_numpy_einsum_rounds_a_row_in_the_order_the_c_reader_uses() -> None:
    """The C forms the star vectors' and the batch quaternions' sums of squares as numpy's
    ``einsum('ij,ij->i')`` does on this build (2-lane SIMD: ``(x*x + z*z) + y*y`` and
    ``(x*x + z*z) + (y*y + w*w)``); on a numpy that rounds otherwise this test fails (and the
    edge tests below would show where). The sequential order differs on many rows: the test
    tells the orders apart."""
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 7, 64, 5000):
        v = rng.standard_normal((n, 3))
        x, y, z = v.T
        assert np.array_equal(np.einsum('ij,ij->i', v, v), (x * x + z * z) + y * y)
        q = rng.standard_normal((n, 4))
        x, y, z, w = q.T
        assert np.array_equal(np.einsum('ij,ij->i', q, q), (x * x + z * z) + (y * y + w * w))
    v = rng.standard_normal((5000, 3))
    x, y, z = v.T
    assert not np.array_equal(np.einsum('ij,ij->i', v, v), (x * x + y * y) + z * z)


# -- random valid messages: the C reads them, with the reference's values ---------------------
@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(FRAMES), st.integers(1, 40))
def test_random_valid_attitudes_compiled_equal_the_reference(seed: int, frame: str,
                                                             n: int) -> None:
    rng = np.random.default_rng(seed)
    raws = [attitude_bytes(int(rng.integers(0, 2**31)) * 10**9 + int(rng.integers(0, 10**9)),
                           random_quaternion(rng), frame) for _ in range(n)]
    for raw in raws:
        assert c_attitude(raw, frame) is not None           # the C itself reads it
        assert check_attitude(raw, frame) is not None
    values = check_attitude_batch(raws, frame)              # one length: the record decode
    assert all(v is not None for v in values)
    mixed = raws + [memoryview(raws[0])]                    # message by message
    assert all(v is not None for v in check_attitude_batch(mixed, frame))
    assert quaternion_stamped_from_cdr(raws[0], frame + 'x') is None


@settings(max_examples=150, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.sampled_from(FRAMES),
       st.lists(st.integers(1, MAX_POINTS), min_size=1, max_size=6))
def test_random_valid_clouds_compiled_equal_the_reference(seed: int, frame: str,
                                                          counts: list[int]) -> None:
    rng = np.random.default_rng(seed)
    raws = [random_cloud(rng, m, frame) for m in counts]
    for raw, m in zip(raws, counts):
        assert c_cloud(raw, frame) is not None               # the C itself reads it
        value = check_cloud(raw, frame)
        assert value is not None and value[1].count == m
        assert check_cloud(raw, frame, None) is not None      # no bound
        assert check_cloud(raw, frame, m - 1) is None         # over max_points: both refuse
    values = check_cloud_batch(raws, frame)
    assert all(v is not None for v in values)


def test_large_clouds_duplicates_infinities_and_non_unit_vectors() -> None:
    """More points than the C's stack buffer of ids (malloc path), and each value check
    failing once: the compiled reader declines, the reference decides, the results agree."""
    rng = np.random.default_rng(3)
    m = 1000
    ids = np.arange(1, m + 1, dtype=np.uint32)
    mags = np.full(m, np.nan, np.float32)
    good = (unit_vectors(rng, m), unit_vectors(rng, m))
    raw = cloud_bytes(7, 'st1', *good, ids, mags)
    assert c_cloud(raw, 'st1', -1) is not None
    assert check_cloud(raw, 'st1', None) is not None
    assert check_cloud(raw, 'st1', m) is not None and check_cloud(raw, 'st1', m - 1) is None
    zeros = np.zeros(m, np.uint32)                           # 0 repeats freely
    assert check_cloud(cloud_bytes(7, 'st1', *good, zeros, mags), 'st1', None) is not None
    # a duplicate id, an infinite magnitude, a NaN or non-unit vector cannot be written: patch
    # the bytes
    data_at = len(raw) - 1 - m * 56

    def patched(index: int, offset: int, value: bytes) -> bytes:
        b = bytearray(raw)
        at = data_at + index * 56 + offset
        b[at:at + len(value)] = value
        return bytes(b)

    cases = [patched(999, 48, ids[:1].tobytes()),
             patched(500, 52, np.float32(-np.inf).tobytes()),
             patched(3, 0, np.float64(np.nan).tobytes()),
             patched(999, 40, np.float64(2.0).tobytes()),
             patched(0, 24, np.float64(1e200).tobytes())]
    for case in cases:
        assert c_cloud(case, 'st1', -1) is None
        assert check_cloud(case, 'st1', None) is None
    values = check_cloud_batch([raw, *cases, raw], 'st1', None)
    assert [v is None for v in values] == [False] + [True] * len(cases) + [False]


# -- the unit-norm edge, ulp by ulp -----------------------------------------------------------
def edge_scales(limit: float) -> list[float]:
    """Scale factors putting a unit vector's norm within +-12 ulps of ``1 + limit`` and of
    ``1 - limit``."""
    out = []
    for base in (1.0 + limit, 1.0 - limit):
        out += [base + k * ULP for k in range(-12, 13)]
    return out


def test_quaternions_at_the_edge_are_read_exactly_when_the_reference_reads_them() -> None:
    rng = np.random.default_rng(4)
    single_flips = batch_flips = 0
    for _ in range(60):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        qs = [q * s for s in edge_scales(LIMIT)]
        raws = [attitude_bytes(123, v) for v in qs]
        for v, raw in zip(qs, raws):
            x, y, z, w = map(float, v)
            seq = abs(math.sqrt(x * x + y * y + z * z + w * w) - 1.0) <= LIMIT
            ein = abs(math.sqrt((x * x + z * z) + (y * y + w * w)) - 1.0) <= LIMIT
            single_flips += seq != ein
            value = check_attitude(raw)
            assert (value is not None) == seq
            assert (c_attitude(raw) is not None) == seq
        homogeneous = check_attitude_batch(raws)            # einsum's order
        per_message = check_attitude_batch(raws + [bytearray(raws[0])])  # the single order
        batch_flips += sum((a is None) != (b is None) for a, b in zip(homogeneous, per_message))
    # the samples straddle the edge and tell the two orders apart: the orders matter here
    assert single_flips > 0 and batch_flips > 0


def test_star_vectors_at_the_edge_are_read_exactly_when_the_reference_reads_them() -> None:
    rng = np.random.default_rng(5)
    read = declined = 0
    for _ in range(40):
        measured, catalog = unit_vectors(rng, 8), unit_vectors(rng, 8)
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        raws = []
        for s in edge_scales(LIMIT):
            for which in (measured, catalog):
                edge = which.copy()
                edge[int(rng.integers(0, 8))] = u * s
                pair = (edge, catalog) if which is measured else (measured, edge)
                raws.append(cloud_bytes(9, 'st2', *pair, np.arange(1, 9, dtype=np.uint32),
                                        np.zeros(8, np.float32)))
        for raw in raws:
            value = check_cloud(raw, 'st2')
            assert (c_cloud(raw, 'st2') is not None) == (value is not None)
            read += value is not None
            declined += value is None
        check_cloud_batch(raws, 'st2')
    assert read > 0 and declined > 0


# -- untrusted bytes: truncations and byte flips ----------------------------------------------
def _c_never_raises(raw: Any) -> None:
    c = wire_c()
    out = np.empty(4)
    for frame in (b'icrf\0', b'st1\0', b''):
        c.quaternion(raw, frame, LIMIT, out)
        c.stars(raw, frame, MAX_POINTS, LIMIT, _new_stars)
        c.stars(raw, frame, -1, LIMIT, _new_stars)


@pytest.fixture(scope='module')
def messages() -> tuple[bytes, bytes]:
    rng = np.random.default_rng(6)
    return attitude_bytes(10**18, random_quaternion(rng)), random_cloud(rng, 12, 'st1')


def test_every_truncation_agrees_with_the_reference_and_never_raises(
        messages: tuple[bytes, bytes]) -> None:
    att, cloud = messages
    assert check_attitude(att) is not None and check_cloud(cloud, 'st1') is not None
    for n in range(len(att)):
        _c_never_raises(att[:n])
        assert check_attitude(att[:n]) is None
    for n in range(len(cloud)):
        _c_never_raises(cloud[:n])
        assert check_cloud(cloud[:n], 'st1') is None
        check_cloud(cloud[:n] + b'\x01' * 8, 'st1')  # a tail that may restore is_dense
    check_attitude_batch([att[:n] for n in range(len(att))] + [att])
    check_cloud_batch([cloud[:n] for n in range(len(cloud))] + [cloud], 'st1')


@pytest.mark.parametrize('kind', ['attitude', 'stars'])
def test_random_byte_flips_never_raise_and_agree_with_the_reference(
        messages: tuple[bytes, bytes], kind: str) -> None:
    """2000 variants, 1 to 3 bytes set to random values (half of them before the quaternion /
    the points: header, sizes, fields); compiled == reference for each, single and batch; some
    variants are read, some not."""
    raw = messages[0] if kind == 'attitude' else messages[1]
    head = 48 if kind == 'attitude' else len(raw) - 1 - 12 * 56
    rng = np.random.default_rng(20261216)
    variants = []
    for _ in range(2000):
        b = bytearray(raw)
        for _ in range(int(rng.integers(1, 4))):
            span = head if rng.random() < 0.5 else len(b)
            b[int(rng.integers(0, span))] = int(rng.integers(0, 256))
        variants.append(bytes(b))
    if kind == 'attitude':
        values = []
        for v in variants:
            _c_never_raises(v)
            values.append(check_attitude(v))
        check_attitude_batch(variants)
    else:
        values = []
        for v in variants:
            _c_never_raises(v)
            values.append(check_cloud(v, 'st1'))
        check_cloud_batch(variants, 'st1')
    read = sum(v is not None for v in values)
    assert 100 < read < len(variants) - 100


def test_other_buffers_and_arguments_agree_with_the_reference(
        messages: tuple[bytes, bytes]) -> None:
    att, cloud = messages
    padded = cloud + b'\0' * (-len(cloud) % 8)
    strided = np.frombuffer(cloud * 2, np.uint8).reshape(2, -1)[:, ::2]
    for raw in (bytearray(att), memoryview(att), np.frombuffer(att, np.uint8), att + b'\0' * 3,
                att.decode('latin-1'), None, 7, strided):
        _c_never_raises(raw)
        check_attitude(raw)
    for raw in (bytearray(cloud), memoryview(cloud), np.frombuffer(cloud, np.uint8),
                memoryview(padded).cast('d'), cloud.decode('latin-1'), None, 7, strided):
        _c_never_raises(raw)
        check_cloud(raw, 'st1')
    # arguments the compiled reader leaves to the Python reader: no frame, a frame with a NUL,
    # a negative or non-int bound, a non-float tolerance
    for frame in (None, 'st\x001'):
        assert same(stars_from_cdr(cloud, frame, MAX_POINTS),
                    reference(stars_from_cdr, cloud, frame, MAX_POINTS))
        assert same(quaternion_stamped_from_cdr(att, frame),
                    reference(quaternion_stamped_from_cdr, att, frame))
    for bound in (-1, 0, 12.5, True):
        assert same(stars_from_cdr(cloud, 'st1', bound),
                    reference(stars_from_cdr, cloud, 'st1', bound))
    assert same(stars_from_cdr(cloud, 'st1', MAX_POINTS, np.float64(TOL)),
                reference(stars_from_cdr, cloud, 'st1', MAX_POINTS, np.float64(TOL)))
    assert check_attitude_batch([]) == [] and check_cloud_batch([], 'st1') == []
