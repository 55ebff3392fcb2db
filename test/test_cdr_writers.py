"""The serialized twins of the output builders (``msg_adapters.cdr`` and the ``..._cdr``
functions): the bytes of ``serialize_message`` of the rclpy builder's message, the same errors.

rclpy leaves the alignment padding of its serialized messages uninitialised (the bytes there
vary from call to call), so "the same bytes" is: the same length, equal bytes outside the
padding runs the writer records, zeros in them; and the bytes decode to a message equal to the
one the rclpy builder's bytes decode to.
"""

from __future__ import annotations

from typing import Any, Callable

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

pytest.importorskip('rclpy')

from geometry_msgs.msg import QuaternionStamped  # noqa: E402
import msg_adapters  # noqa: E402
from msg_adapters import (AdapterError, AdapterReason, attitude_covariance_cdr,  # noqa: E402
                          ellipsoid_cdr, feasible_set_cdr, feasible_set_to_numpy,
                          numpy_to_attitude_covariance, numpy_to_ellipsoid,
                          numpy_to_feasible_set, numpy_to_quaternion_stamped,
                          numpy_to_spd_matrix, quaternion_stamped_cdr, spd_matrix_cdr)
from msg_adapters._common import (INT32_MAX, NS_PER_S, STAMP_NS_MAX,  # noqa: E402
                                  check_unit_quat)
from msg_adapters.cdr import CDR_LE, CdrWriter  # noqa: E402
from msg_adapters.ellipsoid import _LAYOUT, SYMMETRY_RTOL, _validate_matrix  # noqa: E402
from msg_adapters.feasible_set import _feasible_set_writer  # noqa: E402
from msg_adapters.quaternion_stamped import _quaternion_stamped_writer  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

SETTINGS = settings(max_examples=150, deadline=None, derandomize=True)

#: Stamps at the edges of ``builtin_interfaces/Time`` (sec int32, nanosec < 10⁹) and random.
STAMPS = st.one_of(
    st.sampled_from([0, 1, NS_PER_S - 1, NS_PER_S, INT32_MAX * NS_PER_S, STAMP_NS_MAX]),
    st.integers(0, STAMP_NS_MAX))
#: Non-empty frame ids of any length mod 8 (the padding after the string), any code point
#: UTF-8 can encode (surrogates cannot be), NUL included (rclpy ends a string at a NUL).
FRAME_IDS = st.one_of(
    st.sampled_from(['st1', 'icrf', 'réf', '星', 'a\x00b', 'tracker_with_a_long_name']),
    st.text(st.characters(blacklist_categories=('Cs',)), min_size=1, max_size=40))
SEEDS = st.integers(0, 2**32 - 1)


def _assert_same_serialization(ours: bytes, theirs: bytes, padding: list[tuple[int, int]],
                               msg_type: Any) -> None:
    """Same length, equal outside ``padding``, zeros in it, equal decoded messages."""
    assert ours[:4] == CDR_LE and len(ours) == len(theirs)
    pad = np.zeros(len(ours), dtype=bool)
    for start, length in padding:
        pad[start:start + length] = True
    a, b = np.frombuffer(ours, np.uint8), np.frombuffer(theirs, np.uint8)
    assert np.array_equal(a[~pad], b[~pad])
    assert not a[pad].any()
    assert deserialize_message(ours, msg_type) == deserialize_message(theirs, msg_type)


def _unit_quat(rng: np.random.Generator) -> np.ndarray:
    """A unit quaternion off by up to the contract's tolerance on its norm."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q) * (1.0 + rng.uniform(-9e-7, 9e-7))


def _spd(rng: np.random.Generator) -> np.ndarray:
    """A random SPD matrix of random scale (rad², 1e-16 .. 1), exactly symmetric or off by up
    to half the symmetry tolerance."""
    a = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-8, 0)
    p = a @ a.T + 1e-3 * np.max(np.abs(a)) ** 2 * np.eye(3)
    if rng.integers(2):
        e = rng.uniform(-0.5, 0.5, size=(3, 3)) * SYMMETRY_RTOL * np.max(np.abs(p))
        p = p + np.triu(e, 1)
    return p


@SETTINGS
@given(stamp_ns=STAMPS, frame_id=FRAME_IDS, seed=SEEDS,
       form=st.sampled_from(['array', 'list', 'strided', 'float32']))
def test_quaternion_stamped_cdr_is_the_serialized_message(stamp_ns: int, frame_id: str,
                                                          seed: int, form: str) -> None:
    q = _unit_quat(np.random.default_rng(seed))
    arg: Any = {'array': q, 'list': q.tolist(), 'strided': np.repeat(q, 2)[::2],
                'float32': q.astype(np.float32)}[form]
    ours = quaternion_stamped_cdr(stamp_ns, arg, frame_id)
    theirs = serialize_message(numpy_to_quaternion_stamped(stamp_ns, arg, frame_id))
    padding = _quaternion_stamped_writer(stamp_ns, arg, frame_id, 1e-6).padding
    _assert_same_serialization(ours, theirs, padding, QuaternionStamped)
    back = deserialize_message(ours, QuaternionStamped)
    assert back.header.stamp.sec * NS_PER_S + back.header.stamp.nanosec == stamp_ns
    assert back.header.frame_id == frame_id.split('\x00')[0]


@SETTINGS
@given(seed=SEEDS, kind=st.sampled_from(['spd', 'ellipsoid', 'covariance']),
       form=st.sampled_from(['array', 'list', 'transposed', 'fortran']))
def test_spd_matrix_cdr_is_the_serialized_message(seed: int, kind: str, form: str) -> None:
    p = _spd(np.random.default_rng(seed))
    arg: Any = {'array': p, 'list': p.tolist(), 'transposed': p.T.copy().T,
                'fortran': np.asfortranarray(p)}[form]
    ours, msg = {
        'spd': lambda: (spd_matrix_cdr(arg, name='m'), numpy_to_spd_matrix(arg, name='m')),
        'ellipsoid': lambda: (ellipsoid_cdr(arg), numpy_to_ellipsoid(arg)),
        'covariance': lambda: (attitude_covariance_cdr(arg), numpy_to_attitude_covariance(arg)),
    }[kind]()
    _assert_same_serialization(ours, serialize_message(msg), _LAYOUT.padding, Float64MultiArray)
    assert deserialize_message(ours, Float64MultiArray).data.tobytes() == p.tobytes()


@SETTINGS
@given(stamp_ns=STAMPS, frame_id=FRAME_IDS, seed=SEEDS, n=st.integers(0, 200),
       form=st.sampled_from(['array', 'list', 'fortran', 'specials']))
def test_feasible_set_cdr_is_the_serialized_message(stamp_ns: int, frame_id: str, seed: int,
                                                    n: int, form: str) -> None:
    v = np.random.default_rng(seed).normal(size=(n, 3)) * 1e-4
    if form == 'specials' and n:
        v.flat[::7] = np.resize([-0.0, 5e-324, -1e300, 0.0], v.flat[::7].shape)
    # (an empty list is shape (0,), refused by both: the list form only for n > 0)
    arg: Any = {'array': v, 'list': v.tolist() if n else v, 'fortran': np.asfortranarray(v),
                'specials': v}[form]
    ours = feasible_set_cdr(stamp_ns, frame_id, arg)
    theirs = serialize_message(numpy_to_feasible_set(stamp_ns, frame_id, arg))
    padding = _feasible_set_writer(stamp_ns, frame_id, arg).padding
    _assert_same_serialization(ours, theirs, padding, PointCloud2)
    back_stamp_ns, back = feasible_set_to_numpy(deserialize_message(ours, PointCloud2))
    assert back_stamp_ns == stamp_ns and back.tobytes() == v.tobytes()


def _error_of(build: Callable[[], Any]) -> tuple[str, str, AdapterReason, str]:
    # (errstate: the overflowing quaternion's dot product warns, as np.linalg.norm's did)
    with pytest.raises(AdapterError) as info, np.errstate(over='ignore'):
        build()
    return info.value.field, info.value.problem, info.value.reason, str(info.value)


_Q = np.array([0.0, 0.0, 0.0, 1.0])
_P = np.diag([4.0, 2.0, 1.0]) * 1e-10

#: (case, arguments) of inputs the rclpy builders refuse, by kind.
_BAD_QUATERNION_STAMPED = [
    ('wrong shape', (5, [0.0, 0.0, 1.0], 'st1')),
    ('wrong shape 2-D', (5, [_Q], 'st1')),
    ('not numbers', (5, 'abcd', 'st1')),
    ('NaN', (5, [np.nan, 0.0, 0.0, 1.0], 'st1')),
    ('Inf', (5, [0.0, np.inf, 0.0, 1.0], 'st1')),
    ('non-unit', (5, 2 * _Q, 'st1')),
    ('non-unit just beyond tolerance', (5, _Q * (1 + 1.01e-6), 'st1')),
    ('overflowing norm', (5, [1e200, 1e200, 0.0, 0.0], 'st1')),
    ('negative stamp', (-1, _Q, 'st1')),
    ('stamp beyond int32 seconds', (STAMP_NS_MAX + 1, _Q, 'st1')),
    ('float stamp', (1.5, _Q, 'st1')),
    ('bool stamp', (True, _Q, 'st1')),
    ('empty frame', (5, _Q, '')),
    ('frame not a string', (5, _Q, 5)),
    ('frame bytes', (5, _Q, b'st1')),
    ('bad frame and bad quaternion: the frame first', (5, 2 * _Q, None)),
]
_BAD_SPD = [
    ('wrong shape', np.eye(2)),
    ('wrong shape flat', np.ones(9)),
    ('not numbers', [['a'] * 3] * 3),
    ('ragged', [[1.0, 0.0], [0.0]]),
    ('NaN', np.where(np.eye(3) > 0, np.nan, 0.0)),
    ('Inf', np.where(np.arange(9).reshape(3, 3) == 5, np.inf, _P)),
    ('asymmetric', _P + np.triu(np.full((3, 3), 1e-15), 1)),
    ('not positive definite', np.diag([1.0, -1.0, 1.0])),
    ('singular', np.zeros((3, 3))),
    ('symmetric indefinite', np.ones((3, 3))),
]
_BAD_FEASIBLE_SET = [
    ('wrong shape', (5, 'st1', np.zeros((4, 2)))),
    ('wrong shape 1-D', (5, 'st1', np.zeros(3))),
    ('wrong shape 3-D', (5, 'st1', np.zeros((2, 3, 3)))),
    ('not numbers', (5, 'st1', [['x', 'y', 'z']])),
    ('NaN', (5, 'st1', [[0.0, np.nan, 0.0]])),
    ('Inf', (5, 'st1', [[0.0, 0.0, -np.inf]])),
    ('negative stamp', (-3, 'st1', np.zeros((1, 3)))),
    ('stamp beyond int32 seconds', (STAMP_NS_MAX + 1, 'st1', np.zeros((1, 3)))),
    ('float stamp', (2.0, 'st1', np.zeros((1, 3)))),
    ('empty frame', (5, '', np.zeros((1, 3)))),
    ('frame not a string', (5, None, np.zeros((1, 3)))),
]


@pytest.mark.parametrize('case, args', _BAD_QUATERNION_STAMPED,
                         ids=[c for c, _ in _BAD_QUATERNION_STAMPED])
def test_quaternion_stamped_cdr_refuses_what_the_builder_refuses(case: str, args: Any) -> None:
    ours = _error_of(lambda: quaternion_stamped_cdr(*args))
    assert ours == _error_of(lambda: numpy_to_quaternion_stamped(*args))
    expected_reason = {'NaN': AdapterReason.NON_FINITE_VALUE,
                       'Inf': AdapterReason.NON_FINITE_VALUE}.get(
        case, AdapterReason.NON_UNIT_QUATERNION if 'non-unit' in case or 'overflow' in case
        else AdapterReason.MALFORMED)
    assert ours[2] == expected_reason


@pytest.mark.parametrize('case, m', _BAD_SPD, ids=[c for c, _ in _BAD_SPD])
@pytest.mark.parametrize('kind', ['spd', 'ellipsoid', 'covariance'])
def test_spd_matrix_cdr_refuses_what_the_builder_refuses(case: str, m: Any, kind: str) -> None:
    cdr, build = {'spd': (spd_matrix_cdr, numpy_to_spd_matrix),
                  'ellipsoid': (ellipsoid_cdr, numpy_to_ellipsoid),
                  'covariance': (attitude_covariance_cdr, numpy_to_attitude_covariance)}[kind]
    ours = _error_of(lambda: cdr(m))
    assert ours == _error_of(lambda: build(m))
    assert ours[0] == {'spd': 'm_rad2', 'ellipsoid': 'p_rad2', 'covariance': 'c_rad2'}[kind]
    words = {'wrong': 'expected shape', 'not numbers': 'expected a (3, 3)', 'ragged':
             'expected a (3, 3)', 'NaN': 'non-finite', 'Inf': 'non-finite',
             'asymmetric': 'not symmetric'}
    assert next((w for k, w in words.items() if case.startswith(k)),
                'not positive definite') in ours[1]


@pytest.mark.parametrize('case, args', _BAD_FEASIBLE_SET, ids=[c for c, _ in _BAD_FEASIBLE_SET])
def test_feasible_set_cdr_refuses_what_the_builder_refuses(case: str, args: Any) -> None:
    ours = _error_of(lambda: feasible_set_cdr(*args))
    assert ours == _error_of(lambda: numpy_to_feasible_set(*args))
    assert ours[0] == ('vertices_rad' if 'shape' in case or case in ('not numbers', 'NaN', 'Inf')
                       else 'stamp_ns' if 'stamp' in case else 'frame_id')


def _validate_matrix_numpy(p: np.ndarray, path: str, symmetry_rtol: float) -> None:
    """The matrix check as written in numpy before the Python-float form (reference)."""
    if not np.all(np.isfinite(p)):
        raise AdapterError(path, f'non-finite entry in {p.tolist()}')
    scale = float(np.max(np.abs(p)))
    asym = float(np.max(np.abs(p - p.T)))
    if asym > symmetry_rtol * scale:
        raise AdapterError(
            path, f'not symmetric: max|P - P^T| = {asym:.3g} > {symmetry_rtol:g} * max|P| '
            f'= {symmetry_rtol * scale:.3g}')
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(0.5 * (p + p.T))
        raise AdapterError(
            path, f'not positive definite (Cholesky failed), eigenvalues {eig.tolist()}'
        ) from None


def _check_unit_quat_numpy(q: Any, path: str, unit_tolerance: float) -> np.ndarray:
    """The quaternion check as written with np.linalg.norm before the dot-product form."""
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,):
        raise AdapterError(path, f'expected shape (4,), got {a.shape}')
    if not np.all(np.isfinite(a)):
        raise AdapterError(path, f'non-finite component: {a.tolist()}',
                           AdapterReason.NON_FINITE_VALUE)
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > unit_tolerance:
        raise AdapterError(path, f'not unit: norm {n:.9g} (tolerance {unit_tolerance:g})',
                           AdapterReason.NON_UNIT_QUATERNION)
    return a


def _outcome(check: Callable[[], Any]) -> tuple[Any, ...]:
    try:
        check()
    except AdapterError as exc:
        return exc.field, exc.problem, exc.reason
    return ()


_ENTRIES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                     st.sampled_from([0.0, -0.0, 1.0, 1e-300, 5e-324]))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(seed=SEEDS, asym=st.floats(0.0, 3.0), mode=st.sampled_from(['spd', 'any', 'edge']),
       entries=st.lists(_ENTRIES, min_size=9, max_size=9))
def test_validate_matrix_decides_as_the_numpy_formulation(seed: int, asym: float, mode: str,
                                                          entries: list[float]) -> None:
    """The Python-float finiteness / max|P| / max|P - Pᵀ| gives the numpy form's outcome and
    message on SPD matrices perturbed around the symmetry threshold (``asym`` times the
    tolerance), on arbitrary entries (NaN, Inf, huge, subnormal) and exactly at the
    threshold."""
    rng = np.random.default_rng(seed)
    if mode == 'any':
        p = np.array(entries).reshape(3, 3)
    else:
        p = _spd(rng)
        scale = float(np.max(np.abs(p)))
        k = asym if mode == 'spd' else float(rng.integers(0, 3)) / 2 + 0.5
        p[int(rng.integers(3)), (int(rng.integers(3)) + 1) % 3] += k * SYMMETRY_RTOL * scale
    with np.errstate(all='ignore'):
        assert (_outcome(lambda: _validate_matrix(p, 'm', SYMMETRY_RTOL))
                == _outcome(lambda: _validate_matrix_numpy(p, 'm', SYMMETRY_RTOL)))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(entries=st.lists(_ENTRIES, min_size=4, max_size=4), seed=SEEDS,
       near=st.floats(-2e-6, 2e-6), mode=st.sampled_from(['any', 'near unit', 'strided']))
def test_check_unit_quat_decides_as_the_numpy_formulation(entries: list[float], seed: int,
                                                          near: float, mode: str) -> None:
    """The dot-product norm gives np.linalg.norm's outcome and message: arbitrary components
    (NaN, Inf, overflowing squares, subnormal), quaternions around the tolerance, strided
    views."""
    q: Any = np.array(entries)
    if mode != 'any':
        u = np.random.default_rng(seed).normal(size=4)
        q = u / np.linalg.norm(u) * (1.0 + near)
        if mode == 'strided':
            q = np.repeat(q, 3)[::3]
    with np.errstate(all='ignore'):
        assert (_outcome(lambda: check_unit_quat(q, 'q', 1e-6))
                == _outcome(lambda: _check_unit_quat_numpy(q, 'q', 1e-6)))


def test_cdr_writer_aligns_strings_and_ends_them_at_a_nul() -> None:
    """Reference bytes by hand: stamp, string 'ab' (length 3 with its NUL), one byte of
    padding before the 4-aligned uint32, 4 more before the 8-aligned float64."""
    w = CdrWriter()
    w.header(1, 2, 'ab\x00cd')
    w.u8_sequence(b'\x07')
    w.f64_block(np.array([1.0]))
    assert bytes(w.buf) == bytes.fromhex(
        '00010000' '01000000' '02000000' '03000000' '616200' '00' '01000000' '07'
        '000000' '000000000000f03f')
    assert w.padding == [(19, 1), (25, 3)]


def test_the_twins_are_exported() -> None:
    for name in ('quaternion_stamped_cdr', 'spd_matrix_cdr', 'ellipsoid_cdr',
                 'attitude_covariance_cdr', 'feasible_set_cdr', 'marker_array_cdr'):
        assert name in msg_adapters.__all__ and callable(getattr(msg_adapters, name))
