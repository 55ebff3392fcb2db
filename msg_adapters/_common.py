"""Helpers shared by the adapters: attribute access, stamps, headers (internal)."""

from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Any

from builtin_interfaces.msg import Time
from std_msgs.msg import Header

import numpy as np
from numpy.typing import NDArray

from msg_adapters.errors import AdapterError, AdapterReason

#: ``float64`` numpy array (this package's own alias: it imports nothing of the shell).
FloatArray = NDArray[np.float64]

#: The contract's tolerance on ``| ||v|| - 1 |`` of star vectors and quaternions in messages
#: (docs/interfaces.md: "unit to within 1e-6"); the adapters' one tolerance.
CONTRACT_UNIT_TOLERANCE: float = 1e-6

NS_PER_S = 1_000_000_000
INT32_MAX = 2**31 - 1
UINT32_MAX = 2**32 - 1
#: Largest stamp representable by ``builtin_interfaces/Time`` (sec is int32).
STAMP_NS_MAX = INT32_MAX * NS_PER_S + NS_PER_S - 1

_MISSING = object()


def get_field(msg: Any, name: str, path: str) -> Any:
    """Return ``msg.<name>`` or raise :class:`AdapterError` naming ``path`` if it is missing."""
    value = getattr(msg, name, _MISSING)
    if value is _MISSING:
        raise AdapterError(path, f'missing field (got a {type(msg).__name__})')
    return value


def as_int(value: Any, path: str, lo: int, hi: int) -> int:
    """Return ``value`` as ``int`` if it is an integer (not bool) in ``[lo, hi]``."""
    # Fast path for a plain int in range (what rclpy and the bag reader give): the ABC checks
    # below cost about a microsecond a call. Anything else takes the general path unchanged.
    if type(value) is int and lo <= value <= hi:
        return value
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise AdapterError(path, f'expected an integer, got {type(value).__name__} {value!r}')
    v = int(value)
    if not lo <= v <= hi:
        raise AdapterError(path, f'expected an integer in [{lo}, {hi}], got {v}')
    return v


def as_finite_float(value: Any, path: str) -> float:
    """Return ``value`` as ``float`` if it is a finite real number (not bool)."""
    if type(value) is float and math.isfinite(value):  # fast path, as in as_int
        return value
    if isinstance(value, bool) or not isinstance(value, Real):
        raise AdapterError(path, f'expected a float, got {type(value).__name__} {value!r}')
    v = float(value)
    if not math.isfinite(v):
        raise AdapterError(path, f'expected a finite value, got {v!r}',
                           AdapterReason.NON_FINITE_VALUE)
    return v


def as_str(value: Any, path: str) -> str:
    """Return ``value`` if it is a ``str``."""
    if type(value) is str:  # fast path
        return value
    if not isinstance(value, str):
        raise AdapterError(path, f'expected a string, got {type(value).__name__} {value!r}')
    return value


def time_to_stamp_ns(stamp: Any, path: str = 'header.stamp') -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds ``sec * 1e9 + nanosec`` (>= 0)."""
    sec = as_int(get_field(stamp, 'sec', f'{path}.sec'), f'{path}.sec', 0, INT32_MAX)
    nanosec = as_int(
        get_field(stamp, 'nanosec', f'{path}.nanosec'), f'{path}.nanosec', 0, NS_PER_S - 1
    )
    return sec * NS_PER_S + nanosec


def stamp_ns_to_time(stamp_ns: int, path: str = 'stamp_ns') -> Time:
    """Integer nanoseconds (0 .. ``STAMP_NS_MAX``) -> ``builtin_interfaces/Time``."""
    ns = as_int(stamp_ns, path, 0, STAMP_NS_MAX)
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def read_header(msg: Any, expected_frame_id: str | None) -> tuple[int, str]:
    """Return ``(stamp_ns, frame_id)`` of ``msg.header``, checking the frame if one is expected."""
    try:
        header = get_field(msg, 'header', 'header')
        stamp_ns = time_to_stamp_ns(get_field(header, 'stamp', 'header.stamp'))
    except AdapterError as exc:
        raise AdapterError(exc.field, exc.problem, AdapterReason.BAD_STAMP) from None
    try:
        frame_id = as_str(get_field(header, 'frame_id', 'header.frame_id'), 'header.frame_id')
    except AdapterError as exc:
        raise AdapterError(exc.field, exc.problem, AdapterReason.WRONG_FRAME_ID) from None
    if expected_frame_id is not None and frame_id != expected_frame_id:
        raise AdapterError(
            'header.frame_id', f'expected frame {expected_frame_id!r}, got {frame_id!r}',
            AdapterReason.WRONG_FRAME_ID,
        )
    return stamp_ns, frame_id


def check_unit_quat(q: Any, path: str, unit_tolerance: float) -> FloatArray:
    """Return ``q`` as a float64 array ``(4,)``, or raise :class:`AdapterError` (shape: malformed;
    a NaN or Inf: ``NON_FINITE_VALUE``; ``| ||q|| - 1 | > unit_tolerance``:
    ``NON_UNIT_QUATERNION``)."""
    try:
        a = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError):
        raise AdapterError(path, f'expected 4 numbers, got {type(q).__name__}') from None
    if a.shape != (4,):
        raise AdapterError(path, f'expected shape (4,), got {a.shape}')
    # np.linalg.norm of a 1-D float64 array is sqrt(x.dot(x)) (numpy's own code), so this is
    # the same norm to the bit, without norm's overhead (a few µs). A finite dot product means
    # every component is finite (a NaN or Inf component makes it NaN or Inf); a non-finite one
    # (a bad component, or an overflow of huge ones) takes the explicit check.
    x = a.ravel(order='K')  # as norm does: a strided view is copied contiguous first
    sq = float(x.dot(x))
    if not math.isfinite(sq) and not np.all(np.isfinite(a)):
        raise AdapterError(path, f'non-finite component: {a.tolist()}',
                           AdapterReason.NON_FINITE_VALUE)
    n = math.sqrt(sq)
    if abs(n - 1.0) > unit_tolerance:
        raise AdapterError(path, f'not unit: norm {n:.9g} (tolerance {unit_tolerance:g})',
                           AdapterReason.NON_UNIT_QUATERNION)
    return a


def check_header(stamp_ns: int, frame_id: str, allow_empty_frame: bool = False
                 ) -> tuple[int, int]:
    """The checks of :func:`make_header` (same arguments): ``(sec, nanosec)`` of the stamp, for
    the CDR writers, which need no ``Header`` object."""
    as_str(frame_id, 'frame_id')
    if not frame_id and not allow_empty_frame:
        raise AdapterError('frame_id', 'expected a non-empty frame name, got an empty string')
    ns = as_int(stamp_ns, 'stamp_ns', 0, STAMP_NS_MAX)  # as stamp_ns_to_time checks it
    return ns // NS_PER_S, ns % NS_PER_S


def make_header(stamp_ns: int, frame_id: str, allow_empty_frame: bool = False) -> Header:
    """``std_msgs/Header`` for ``stamp_ns`` and ``frame_id`` (non-empty unless allowed)."""
    sec, nanosec = check_header(stamp_ns, frame_id, allow_empty_frame)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)
