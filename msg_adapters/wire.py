"""Serialized tracker messages (the CDR bytes DDS and rosbag2 carry) -> the adapters' values.

Two layers, no rclpy:

* the plain CDR reader of the two tracker types, :func:`read_quaternion_stamped` and
  :func:`read_pointcloud2`: ``struct`` reads into read-only named tuples with the rclpy
  attribute names (:class:`CdrQuaternionStamped`, :class:`CdrPointCloud2`), raising
  :class:`NotPlainCdr` for any byte string it does not take as plain CDR (the offline decoder
  ``startracker_align.bags.decode_tracker_message`` then asks rclpy);
* the one-step readers :func:`quaternion_stamped_from_cdr` and :func:`stars_from_cdr` (and
  :func:`quaternion_stamped_batch_cdr`, :func:`stars_batch_cdr` over many byte strings of one
  topic), from the bytes straight to the values :func:`~msg_adapters.quaternion_stamped_to_numpy`
  / :func:`~msg_adapters.pointcloud2_to_stars` return for the deserialized message, with the
  rule of ``msg_adapters.batch``: values only when every check of the per-message adapter is
  proven to pass (the same rules on the same values, unit tests with
  :data:`~msg_adapters.batch.NORM_MARGIN` to spare), ``None`` otherwise ("not proven valid: ask
  the per-message adapter on the deserialized message"). ``None`` covers everything unusual:
  another encapsulation than plain little-endian CDR, lengths past the end of the bytes, a string
  without its NUL or not UTF-8, ``is_bigendian`` not 0, a boolean byte not 0/1, padded rows,
  an empty cloud, a layout the adapter refuses. These readers never raise on any byte string and
  never read past its end (every ``struct`` read is bounded by a length test or by
  ``unpack_from``'s own).

The compiled reader (``msg_adapters._wire_c``, ``msg_adapters/csrc/_wire_c.c``, the kernel
``wire_c`` of ``startracker_align.core.kernels``) accelerates the common case of the four
one-step readers: plain CDR_LE, the expected frame given, and for clouds exactly the contract's
field list (``stars_to_pointcloud2``'s: names, offsets, datatypes, counts, ``point_step`` 56)
with packed rows. It applies the same checks with the same floating-point operations in the
same order (the single attitude reader's sum of four squares; numpy ``einsum``'s order for the
batch attitude reader and the star vectors, see the C file), copies the values out of the bytes
and returns them, or declines; a decline runs the Python reader (the reference, unchanged),
which decides. The outcome of every call is therefore the Python reader's, bit for bit (same
dtypes and shapes, fresh C-contiguous arrays); only the batch readers' array sharing differs:
compiled, every attitude is a row of one ``(N, 4)`` array and every cloud has arrays of its own
(not row slices of arrays shared by the batch). :func:`stars_batch_cdr_as` is
:func:`stars_batch_cdr` with each cloud's arrays in the caller's own record (the compiled reader
makes it when it allocates the arrays: no :class:`StarArrays` in between). This package never
imports ``startracker_align``: the shell installs the switch with :func:`set_kernel_lookup`
(``startracker_align.feed`` does, at import, with ``kernels.get('wire_c')``); until then, and
whenever the lookup returns ``None`` (``STARTRACKER_ALIGN_KERNELS=reference``,
``kernels.reference_only('wire_c')``, the extension not built), only the Python readers run.

Layout of the two messages (CDR, offsets of the body, which follows the 4-byte encapsulation
header ``00 01 xx xx``; each primitive aligned to its size within the body):
``QuaternionStamped``: ``int32 sec, uint32 nanosec, uint32 len, frame_id[len] (NUL included),
pad to 8, float64 x, y, z, w``. ``PointCloud2``: the same header, pad to 4, ``uint32 height,
width, len(fields)``, per field ``uint32 len, name[len], pad to 4, uint32 offset, uint8
datatype, pad, uint32 count``, ``bool is_bigendian``, pad to 4, ``uint32 point_step, row_step,
len(data)``, ``data``, ``bool is_dense``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import math
import struct
from types import ModuleType, SimpleNamespace
from typing import Any, NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray

from msg_adapters._common import CONTRACT_UNIT_TOLERANCE, NS_PER_S, FloatArray
from msg_adapters.batch import NORM_MARGIN, _decode_group, _stars_proven
from msg_adapters.star_cloud import (
    _LAYOUT_CACHE,
    STAR_UNIT_TOLERANCE,
    StarArrays,
    _Layout,
    _layout,
    star_columns,
)


R = TypeVar('R')


# -- the plain CDR reader (named tuples) ------------------------------------------------------
class CdrTime(NamedTuple):
    """``builtin_interfaces/msg/Time`` as decoded by the plain CDR reader."""

    sec: int
    nanosec: int


class CdrHeader(NamedTuple):
    """``std_msgs/msg/Header`` as decoded by the plain CDR reader."""

    stamp: CdrTime
    frame_id: str


class CdrQuaternion(NamedTuple):
    """``geometry_msgs/msg/Quaternion`` as decoded by the plain CDR reader."""

    x: float
    y: float
    z: float
    w: float


class CdrQuaternionStamped(NamedTuple):
    """``geometry_msgs/msg/QuaternionStamped`` as decoded by :func:`read_quaternion_stamped`."""

    header: CdrHeader
    quaternion: CdrQuaternion


class CdrPointField(NamedTuple):
    """``sensor_msgs/msg/PointField`` as decoded by the plain CDR reader."""

    name: str
    offset: int
    datatype: int
    count: int  # type: ignore[assignment]  # rclpy's name; shadows tuple.count, on purpose


class CdrPointCloud2(NamedTuple):
    """``sensor_msgs/msg/PointCloud2`` as decoded by :func:`read_pointcloud2`.

    ``fields`` is a tuple; ``data`` is a read-only ``memoryview`` into the CDR bytes (no copy).
    """

    header: CdrHeader
    height: int
    width: int
    fields: tuple[CdrPointField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: memoryview
    is_dense: bool


class NotPlainCdr(Exception):
    """Bytes the plain CDR reader does not take (not plain CDR, truncated, odd values)."""


#: struct layouts by byte order (``<`` little, ``>`` big endian) of the fixed-size runs.
_CDR_STRUCTS: dict[str, dict[str, struct.Struct]] = {
    order: {
        'header': struct.Struct(order + 'iII'),  # stamp.sec, stamp.nanosec, len(frame_id)
        'quat': struct.Struct(order + '4d'),
        'u32x3': struct.Struct(order + '3I'),
        'u32': struct.Struct(order + 'I'),
        'field': struct.Struct(order + 'IB3xI'),  # offset, datatype, (pad), count
    }
    for order in '<>'
}
_LE = _CDR_STRUCTS['<']
#: Encapsulation identifier (2nd byte of the CDR header) -> struct byte order: plain CDR only.
_CDR_ENCAPSULATION = {0x00: '>', 0x01: '<'}
#: What the plain reader can meet in bytes it was not written for (all mean "not plain").
_READ_ERRORS = (NotPlainCdr, struct.error, IndexError)


def _cdr_string(buf: bytes | memoryview, pos: int, length: int) -> str:
    """A CDR string of ``length`` bytes (NUL included) at ``pos``; ASCII/UTF-8, no inner NUL."""
    end = pos + length
    if length < 1 or end > len(buf) or buf[end - 1] != 0:
        raise NotPlainCdr
    raw = bytes(buf[pos:end - 1])
    if b'\x00' in raw:
        raise NotPlainCdr
    try:
        return raw.decode('utf-8')
    except UnicodeDecodeError:
        raise NotPlainCdr from None


def _cdr_header(buf: memoryview, s: dict[str, struct.Struct]) -> tuple[CdrHeader, int]:
    """``std_msgs/Header`` at the start of the body; returns it and the position after it."""
    sec, nanosec, length = s['header'].unpack_from(buf, 0)
    frame_id = _cdr_string(buf, 12, length)
    return CdrHeader(CdrTime(sec, nanosec), frame_id), 12 + length


def _cdr_bool(buf: bytes | memoryview, pos: int) -> bool:
    value = buf[pos]  # IndexError past the end
    if value > 1:  # Fast-CDR refuses anything but 0 and 1
        raise NotPlainCdr
    return value == 1


#: Recently decoded ``fields`` sections: ``{(byte order, count): [(section bytes, fields)]}``.
#: Every cloud of a tracker carries the same fields, so their bytes repeat; a section that
#: differs (other fields, or other uninitialised padding bytes) is decoded and remembered.
_FIELDS_CACHE: dict[tuple[str, int], list[tuple[bytes, tuple[CdrPointField, ...]]]] = {}
_FIELDS_CACHE_PER_KEY = 4


def _cdr_point_fields(
    buf: bytes | memoryview, start: int, n_fields: int, s: dict[str, struct.Struct]
) -> tuple[tuple[CdrPointField, ...], int]:
    """The ``fields`` sequence body (``n_fields`` PointField) at the 4-aligned ``start`` (in the
    body or in the whole message: the body starts at 4, so 4-alignment is the same)."""
    if n_fields > (len(buf) - start) // 12:  # each field takes at least 12 bytes
        raise NotPlainCdr
    key = (s['u32'].format[0], n_fields)
    known = _FIELDS_CACHE.setdefault(key, [])
    for section, fields in known:
        end = start + len(section)
        if buf[start:end] == section:
            return fields, end
    u32, field_struct = s['u32'], s['field']
    out = []
    pos = start
    for _ in range(n_fields):
        pos += -pos % 4
        (length,) = u32.unpack_from(buf, pos)
        name = _cdr_string(buf, pos + 4, length)
        pos += 4 + length
        pos += -pos % 4
        offset, datatype, count = field_struct.unpack_from(buf, pos)
        pos += 12
        out.append(CdrPointField(name, offset, datatype, count))
    fields = tuple(out)
    known.insert(0, (bytes(buf[start:pos]), fields))
    del known[_FIELDS_CACHE_PER_KEY:]
    return fields, pos


def _body(raw: bytes | memoryview) -> tuple[memoryview, dict[str, struct.Struct]]:
    """The body (after the encapsulation header) and the struct set of its byte order."""
    if len(raw) < 4 or raw[0] != 0:
        raise NotPlainCdr
    order = _CDR_ENCAPSULATION.get(raw[1])
    if order is None:
        raise NotPlainCdr
    return memoryview(raw)[4:], _CDR_STRUCTS[order]


def read_quaternion_stamped(raw: bytes | memoryview) -> CdrQuaternionStamped:
    """``geometry_msgs/msg/QuaternionStamped`` from plain CDR (either byte order).

    Raises:
        NotPlainCdr: anything else (other encapsulation, truncated, a string that is not
            NUL-terminated UTF-8 without inner NUL).
    """
    try:
        buf, s = _body(raw)
        header, pos = _cdr_header(buf, s)
        pos += -pos % 8
        return CdrQuaternionStamped(header, CdrQuaternion(*s['quat'].unpack_from(buf, pos)))
    except _READ_ERRORS:
        raise NotPlainCdr from None


def read_pointcloud2(raw: bytes | memoryview) -> CdrPointCloud2:
    """``sensor_msgs/msg/PointCloud2`` from plain CDR (either byte order); ``data`` a
    memoryview into ``raw``. Trailing bytes (middleware alignment padding) are ignored.

    Raises:
        NotPlainCdr: as :func:`read_quaternion_stamped`, and booleans other than 0/1.
    """
    try:
        buf, s = _body(raw)
        header, pos = _cdr_header(buf, s)
        pos += -pos % 4
        height, width, n_fields = s['u32x3'].unpack_from(buf, pos)
        fields, pos = _cdr_point_fields(buf, pos + 12, n_fields, s)
        is_bigendian = _cdr_bool(buf, pos)
        pos += 1
        pos += -pos % 4
        point_step, row_step, n_data = s['u32x3'].unpack_from(buf, pos)
        pos += 12
        end = pos + n_data
        if end >= len(buf):  # the data and then is_dense
            raise NotPlainCdr
        return CdrPointCloud2(header, height, width, fields, is_bigendian, point_step,
                              row_step, buf[pos:end], _cdr_bool(buf, end))
    except _READ_ERRORS:
        raise NotPlainCdr from None


# -- one step: bytes -> the adapters' values ------------------------------------------------
def _no_kernel() -> ModuleType | None:
    return None


#: ``() -> the compiled reader module or None``: see :func:`set_kernel_lookup`.
_KERNEL_LOOKUP: list[Callable[[], ModuleType | None]] = [_no_kernel]


def set_kernel_lookup(lookup: Callable[[], ModuleType | None] | None) -> None:
    """Install the switch of the compiled reader: ``lookup()`` is asked at every call of the
    one-step readers and returns the module ``msg_adapters._wire_c`` to use, or ``None`` for the
    Python readers only (``lookup`` None: the Python readers only, the default)."""
    _KERNEL_LOOKUP[0] = _no_kernel if lookup is None else lookup


def _kernel_args(expected_frame_id: str | None, max_points: Any, unit_tolerance: Any
                 ) -> tuple[bytes, int, float] | None:
    """``(frame bytes, max_points (-1: none), unit_tolerance - NORM_MARGIN)`` for the compiled
    reader: only for the common argument types (a ``str`` frame with a plain CDR form, ``None``
    or a non-negative ``int`` bound, a ``float`` tolerance); ``None``: the Python reader."""
    if type(expected_frame_id) is not str or type(unit_tolerance) is not float:
        return None
    want = _frame_bytes(expected_frame_id)
    if want is None:
        return None
    if max_points is None:
        bound = -1
    elif type(max_points) is int and max_points >= 0:
        bound = min(max_points, 2**62)  # a cloud of more points cannot fit in any buffer
    else:
        return None
    return want, bound, unit_tolerance - NORM_MARGIN


#: ``record(measured_unit, catalog_unit, star_id, magnitude) -> R``: the record of one cloud
#: (:func:`stars_batch_cdr_as`) holding its four fresh arrays, ``(m, 3)`` float64 twice,
#: ``(m,)`` uint32, ``(m,)`` float32; :class:`StarArrays` is one.
StarsRecord = Callable[[FloatArray, FloatArray, NDArray[np.uint32], NDArray[np.float32]], R]
#: ``alloc(n) -> (record, measured, catalog, star_id, magnitude)``: the compiled reader's
#: allocation of a cloud of ``n`` stars (it fills the four arrays in place, returns the record).
_Alloc = Callable[[int], tuple[Any, FloatArray, FloatArray, NDArray[np.uint32],
                               NDArray[np.float32]]]
_EMPTY = np.empty
_F8, _U4, _F4 = np.dtype(np.float64), np.dtype(np.uint32), np.dtype(np.float32)


def _allocator(record: StarsRecord[Any]) -> _Alloc:
    """The compiled reader's ``alloc`` for records made by ``record`` (called before the arrays
    are filled: it keeps them, never reads them)."""
    def alloc(n: int) -> tuple[Any, FloatArray, FloatArray, NDArray[np.uint32],
                               NDArray[np.float32]]:
        measured = _EMPTY((n, 3), _F8)
        catalog = _EMPTY((n, 3), _F8)
        star_id = _EMPTY(n, _U4)
        magnitude = _EMPTY(n, _F4)
        return record(measured, catalog, star_id, magnitude), measured, catalog, star_id, magnitude
    return alloc


#: The arrays the compiled reader fills for a cloud, and their :class:`StarArrays`.
_new_stars = _allocator(StarArrays)
#: :func:`_allocator` of the records asked for lately (:func:`stars_batch_cdr_as`).
_ALLOCATORS: dict[Any, _Alloc] = {StarArrays: _new_stars}


#: Little-endian plain CDR encapsulation (``CDR_LE``), the only one the one-step readers take.
_CDR_LE_ID = (0x00, 0x01)
#: After the encapsulation header: stamp.sec (int32), stamp.nanosec (uint32), len(frame_id).
_HEAD = struct.Struct('<4xiII')
_HEAD_SIZE = 16
_QUAT = struct.Struct('<4d')
#: The UTF-8 bytes + NUL of expected frame ids (``None``: the id holds a NUL, never plain).
_FRAME_BYTES: dict[str, bytes | None] = {}


def _frame_bytes(frame_id: str) -> bytes | None:
    """``frame_id`` as CDR string bytes (UTF-8 and the NUL); ``None`` if no plain CDR string
    decodes to it (an inner NUL, or a lone surrogate that has no UTF-8 form)."""
    if frame_id not in _FRAME_BYTES:
        try:
            encoded = frame_id.encode('utf-8')
        except UnicodeEncodeError:
            encoded = b'\x00'
        if len(_FRAME_BYTES) >= 64:
            _FRAME_BYTES.clear()
        _FRAME_BYTES[frame_id] = None if b'\x00' in encoded else encoded + b'\x00'
    return _FRAME_BYTES[frame_id]


def _plain_buffer(raw: Any) -> bytes | memoryview | None:
    """``raw`` if it is ``bytes``, else a flat byte view of it; ``None`` if it has no such view
    (not a buffer, multi-dimensional, not contiguous)."""
    if type(raw) is bytes:
        return raw
    try:
        view = memoryview(raw)
    except TypeError:
        return None
    if not view.c_contiguous:
        return None
    return view.cast('B') if view.format != 'B' or view.ndim != 1 else view


def _stamp_after_header(raw: bytes | memoryview, expected_frame_id: str | None
                        ) -> tuple[int, int] | None:
    """``(stamp_ns, position after frame_id)`` when ``raw`` starts with the CDR_LE header and a
    ``std_msgs/Header`` that passes ``read_header``'s checks (sec >= 0, nanosec < 1e9, the
    frame a plain string equal to ``expected_frame_id``); ``None`` otherwise."""
    if len(raw) < _HEAD_SIZE or (raw[0], raw[1]) != _CDR_LE_ID:
        return None
    sec, nanosec, length = _HEAD.unpack_from(raw)
    if sec < 0 or nanosec >= NS_PER_S:  # sec is an int32, nanosec a uint32
        return None
    end = _HEAD_SIZE + length
    if expected_frame_id is not None:
        want = _frame_bytes(expected_frame_id)
        if want is None or length != len(want) or raw[_HEAD_SIZE:end] != want:
            return None
    else:
        try:
            _cdr_string(memoryview(raw), _HEAD_SIZE, length)
        except NotPlainCdr:
            return None
    return sec * NS_PER_S + nanosec, end


def quaternion_stamped_from_cdr(
    raw: bytes | memoryview,
    expected_frame_id: str | None = None,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> tuple[int, FloatArray] | None:
    """A serialized ``QuaternionStamped`` read in one step (the compiled reader first, when
    active and the arguments are the common ones; the Python reader where it declines).

    Args:
        raw: the CDR bytes (as ``rclpy.serialization.serialize_message`` or a bag gives them).
        expected_frame_id, unit_tolerance: as :func:`~msg_adapters.quaternion_stamped_to_numpy`.

    Returns:
        ``(stamp_ns, q_xyzw)`` (``q_xyzw`` a fresh ``(4,)`` float64 array, the components as
        serialized) exactly as :func:`~msg_adapters.quaternion_stamped_to_numpy` returns them
        for the deserialized message, when plain CDR_LE bytes pass every check of it (the unit
        test with :data:`~msg_adapters.batch.NORM_MARGIN` to spare: the norm here is a sum of
        four squares, rounded otherwise than the adapter's dot product by ~1e-16); ``None``
        otherwise (never raises).
    """
    kernel = _KERNEL_LOOKUP[0]()
    if kernel is not None:
        args = _kernel_args(expected_frame_id, None, unit_tolerance)
        if args is not None:
            q = np.empty(4, dtype=np.float64)
            stamp_ns = kernel.quaternion(raw, args[0], args[2], q)
            if stamp_ns is not None:
                return stamp_ns, q
    return _quaternion_stamped_from_cdr_py(raw, expected_frame_id, unit_tolerance)


def _quaternion_stamped_from_cdr_py(
    raw: bytes | memoryview, expected_frame_id: str | None, unit_tolerance: float
) -> tuple[int, FloatArray] | None:
    """:func:`quaternion_stamped_from_cdr` in Python (the reference)."""
    buf = _plain_buffer(raw)
    if buf is None:
        return None
    head = _stamp_after_header(buf, expected_frame_id)
    if head is None:
        return None
    stamp_ns, end = head
    at = end + (-(end - 4) % 8)  # float64 aligned to 8 within the body
    if at + 32 > len(buf):
        return None
    x, y, z, w = _QUAT.unpack_from(buf, at)
    # NaN fails the test, an infinite or huge component makes the sum inf: fails too
    if not abs(math.sqrt(x * x + y * y + z * z + w * w) - 1.0) <= unit_tolerance - NORM_MARGIN:
        return None
    return stamp_ns, np.array((x, y, z, w), dtype=np.float64)


#: A serialized ``QuaternionStamped`` of a given total length and frame, for one np.frombuffer
#: over many: the 16 header bytes, the frame and its padding, the quaternion.
def _quaternion_record(length: int, frame_len: int) -> np.dtype | None:
    end = _HEAD_SIZE + frame_len
    at = end + (-(end - 4) % 8)
    if at + 32 > length:
        return None
    spec: Any = {'names': ['enc', 'sec', 'nanosec', 'len', 'frame', 'q'],
                 'formats': ['V2', '<i4', '<u4', '<u4', f'V{frame_len}', ('<f8', (4,))],
                 'offsets': [0, 4, 8, 12, _HEAD_SIZE, at], 'itemsize': length}
    record: np.dtype[Any] = np.dtype(spec)
    return record


def quaternion_stamped_batch_cdr(
    raws: Sequence[bytes | memoryview],
    expected_frame_id: str | None = None,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> list[tuple[int, FloatArray] | None]:
    """Many serialized ``QuaternionStamped`` of one topic: per message, as
    :func:`quaternion_stamped_from_cdr`, the per-message adapter's values or ``None`` (the
    unit test here is the batch adapter's ``einsum`` norm, with the same margin; ``q_xyzw`` a
    row of one ``(N, 4)`` array).

    When every message has the same length and an ``expected_frame_id`` is given (a tracker's
    attitude topic: the frame and hence the layout are fixed), the bytes are read with one
    ``np.frombuffer`` of a record dtype and checked column-wise; otherwise message by message.
    The compiled reader makes the same choice (and the same norm with it) for every message;
    the messages it declines are read by the Python reader as the batch would read them.
    """
    kernel = _KERNEL_LOOKUP[0]()
    args = None if kernel is None else _kernel_args(expected_frame_id, None, unit_tolerance)
    if kernel is None or args is None or not raws:
        return _quaternion_stamped_batch_cdr_py(raws, expected_frame_id, unit_tolerance)
    q_all = np.empty((len(raws), 4), dtype=np.float64)
    homogeneous, stamps = kernel.quaternion_batch(raws, args[0], args[2], q_all)
    out: list[tuple[int, FloatArray] | None] = [
        None if s is None else (s, q_all[i]) for i, s in enumerate(stamps)]
    declined = [i for i, s in enumerate(stamps) if s is None]
    if declined:
        rest = [raws[i] for i in declined]
        # a part of a record-decoded batch is one too (same type and length); otherwise the
        # Python batch reads message by message: read these so
        values = (_quaternion_stamped_batch_cdr_py(rest, expected_frame_id, unit_tolerance)
                  if homogeneous else
                  [_quaternion_stamped_from_cdr_py(r, expected_frame_id, unit_tolerance)
                   for r in rest])
        for i, value in zip(declined, values):
            out[i] = value
    return out


def _quaternion_stamped_batch_cdr_py(
    raws: Sequence[bytes | memoryview], expected_frame_id: str | None, unit_tolerance: float
) -> list[tuple[int, FloatArray] | None]:
    """:func:`quaternion_stamped_batch_cdr` in Python (the reference)."""
    want = None if expected_frame_id is None else _frame_bytes(expected_frame_id)
    if want is None or not raws or any(type(r) is not bytes for r in raws):
        return [_quaternion_stamped_from_cdr_py(r, expected_frame_id, unit_tolerance)
                for r in raws]
    length = len(raws[0])
    record = _quaternion_record(length, len(want))
    if record is None or any(len(r) != length for r in raws):
        return [_quaternion_stamped_from_cdr_py(r, expected_frame_id, unit_tolerance)
                for r in raws]
    rec = np.frombuffer(b''.join(raws), dtype=record)
    q_all = np.array(rec['q'], dtype=np.float64, order='C')
    sec = rec['sec'].astype(np.int64)
    nanosec = rec['nanosec'].astype(np.int64)
    ok = (rec['enc'] == np.void(bytes(_CDR_LE_ID))) & (rec['len'] == len(want))
    ok &= rec['frame'] == np.void(want)
    ok &= (sec >= 0) & (nanosec < NS_PER_S)
    with np.errstate(over='ignore', invalid='ignore'):
        norm = np.sqrt(np.einsum('ij,ij->i', q_all, q_all))
        ok &= np.abs(norm - 1.0) <= unit_tolerance - NORM_MARGIN
    stamps = (sec * NS_PER_S + nanosec).tolist()
    return [(stamps[i], q_all[i]) if good else None for i, good in enumerate(ok.tolist())]


def _cloud_layout(fields: tuple[CdrPointField, ...], point_step: int) -> _Layout | None:
    """The decoding layout of serialized ``fields``, validated as the per-message adapter
    validates the deserialized message's (:func:`~msg_adapters.star_cloud._layout`, whose cache
    key is ``(point_step, (name, offset, datatype, count), ...)``: the field tuples compare
    and hash as those); ``None`` for a layout the adapter refuses."""
    layout = _LAYOUT_CACHE.get((point_step, *fields))
    if layout is not None:
        return layout
    try:
        return _layout(SimpleNamespace(fields=fields), point_step)
    except ValueError:  # AdapterError, or numpy refusing a dtype of absurd offsets / size
        return None


def _cloud_head(buf: bytes | memoryview, expected_frame_id: str | None, max_points: int | None
                ) -> tuple[int, int, _Layout, int] | None:
    """``(stamp_ns, n_points, layout, data offset)`` of a serialized cloud whose header, sizes
    and layout pass every structural check of :func:`~msg_adapters.pointcloud2_to_stars`, with
    packed rows and at least one point (the batch adapter's cases); ``None`` otherwise."""
    head = _stamp_after_header(buf, expected_frame_id)
    if head is None:
        return None
    stamp_ns, pos = head
    pos += -pos % 4  # the body starts at 4: 4-alignment in the body is 4-alignment here
    n = len(buf)
    if pos + 12 > n:
        return None
    height, width, n_fields = _LE['u32x3'].unpack_from(buf, pos)
    try:
        fields, pos = _cdr_point_fields(buf, pos + 12, n_fields, _LE)
    except _READ_ERRORS:
        return None
    if pos >= n or buf[pos] != 0:  # is_bigendian: false only
        return None
    pos += 1
    pos += -pos % 4
    if pos + 12 > n:
        return None
    point_step, row_step, n_data = _LE['u32x3'].unpack_from(buf, pos)
    data_at = pos + 12
    end = data_at + n_data
    if end >= n or buf[end] > 1:  # the data, then is_dense (a bool: 0 or 1)
        return None
    n_points = height * width
    if n_points == 0 or (max_points is not None and n_points > max_points):
        return None
    if row_step != width * point_step or n_data != height * row_step:
        return None
    layout = _cloud_layout(fields, point_step)
    if layout is None:
        return None
    return stamp_ns, n_points, layout, data_at


def stars_from_cdr(
    raw: bytes | memoryview,
    expected_frame_id: str | None = None,
    max_points: int | None = None,
    unit_tolerance: float = STAR_UNIT_TOLERANCE,
) -> tuple[int, StarArrays] | None:
    """A serialized stars ``PointCloud2`` read in one step.

    Args:
        raw: the CDR bytes.
        expected_frame_id, max_points, unit_tolerance: as
            :func:`~msg_adapters.pointcloud2_to_stars`.

    Returns:
        ``(stamp_ns, stars)`` with the values :func:`~msg_adapters.star_cloud_stamp_ns` and
        :func:`~msg_adapters.pointcloud2_to_stars` return for the deserialized message (fresh
        C-contiguous arrays, decoded with the adapter's layout and :func:`star_columns`), when
        plain CDR_LE bytes pass every check of them as in ``msg_adapters.batch`` (packed rows,
        at least one point, unit tests with ``NORM_MARGIN`` to spare); ``None`` otherwise
        (never raises). The compiled reader first, when active, for the contract's layout.
    """
    kernel = _KERNEL_LOOKUP[0]()
    if kernel is not None:
        args = _kernel_args(expected_frame_id, max_points, unit_tolerance)
        if args is not None:
            read: tuple[int, StarArrays] | None = kernel.stars(raw, *args, _new_stars)
            if read is not None:
                return read
    return _stars_from_cdr_py(raw, expected_frame_id, max_points, unit_tolerance)


def _stars_from_cdr_py(raw: bytes | memoryview, expected_frame_id: str | None,
                       max_points: int | None, unit_tolerance: float
                       ) -> tuple[int, StarArrays] | None:
    """:func:`stars_from_cdr` in Python (the reference)."""
    buf = _plain_buffer(raw)
    if buf is None:
        return None
    head = _cloud_head(buf, expected_frame_id, max_points)
    if head is None:
        return None
    stamp_ns, n_points, layout, data_at = head
    points = np.frombuffer(buf, dtype=layout.dtype, count=n_points, offset=data_at)
    measured, catalog, star_id, magnitude = star_columns(points, layout, n_points)
    if not _stars_proven(measured, catalog, star_id, magnitude, unit_tolerance):
        return None
    return stamp_ns, StarArrays(measured, catalog, star_id, magnitude)


def stars_batch_cdr(
    raws: Sequence[bytes | memoryview],
    expected_frame_id: str | None = None,
    max_points: int | None = None,
    unit_tolerance: float = STAR_UNIT_TOLERANCE,
) -> list[tuple[int, StarArrays] | None]:
    """Many serialized stars clouds of one topic: per message, as :func:`stars_from_cdr`, the
    per-message adapter's values or ``None``; the clouds of one layout are decoded and checked
    together (``msg_adapters.batch``'s group decoder: ``stars`` arrays are row slices of arrays
    shared by the batch). The compiled reader first, when active: the clouds it reads have
    arrays of their own; those it declines are read by the Python reader (a cloud's outcome does
    not depend on the other clouds of the batch)."""
    return stars_batch_cdr_as(StarArrays, raws, expected_frame_id, max_points, unit_tolerance)


def stars_batch_cdr_as(
    record: StarsRecord[R],
    raws: Sequence[bytes | memoryview],
    expected_frame_id: str | None = None,
    max_points: int | None = None,
    unit_tolerance: float = STAR_UNIT_TOLERANCE,
) -> list[tuple[int, R] | None]:
    """:func:`stars_batch_cdr` with every cloud's arrays in a record of the caller's
    (``record(measured_unit, catalog_unit, star_id, magnitude)``, e.g. the shell's own star
    type) instead of a :class:`StarArrays`: the same values, no second object per cloud.

    ``record`` must keep the arrays it is given and not read them: for the clouds the compiled
    reader reads it is called with the fresh ``np.empty`` arrays the reader then fills
    (``(m, 3)`` float64 twice, ``(m,)`` uint32, ``(m,)`` float32, ``m >= 1``); for the others
    with the Python reader's arrays, once they hold the values.
    """
    kernel = _KERNEL_LOOKUP[0]()
    args = None if kernel is None else _kernel_args(expected_frame_id, max_points,
                                                    unit_tolerance)
    if kernel is None or args is None:
        return _records(record, _stars_batch_cdr_py(raws, expected_frame_id, max_points,
                                                    unit_tolerance))
    alloc = _ALLOCATORS.get(record)
    if alloc is None:
        if len(_ALLOCATORS) >= 16:
            _ALLOCATORS.clear()
            _ALLOCATORS[StarArrays] = _new_stars
        alloc = _ALLOCATORS[record] = _allocator(record)
    out: list[tuple[int, R] | None] = kernel.stars_batch(raws, *args, alloc)
    declined = [i for i, value in enumerate(out) if value is None]
    if declined:
        values = _records(record, _stars_batch_cdr_py(
            [raws[i] for i in declined], expected_frame_id, max_points, unit_tolerance))
        for i, value in zip(declined, values):
            out[i] = value
    return out


def _records(record: StarsRecord[R], values: list[tuple[int, StarArrays] | None]
             ) -> list[tuple[int, R] | None]:
    """``values`` with each cloud's arrays in ``record`` (unchanged for :class:`StarArrays`)."""
    if record is StarArrays:
        return values  # type: ignore[return-value]  # R is StarArrays
    return [None if v is None else (v[0], record(v[1].measured_unit, v[1].catalog_unit,
                                                 v[1].star_id, v[1].magnitude))
            for v in values]


def _stars_batch_cdr_py(raws: Sequence[bytes | memoryview], expected_frame_id: str | None,
                        max_points: int | None, unit_tolerance: float
                        ) -> list[tuple[int, StarArrays] | None]:
    """:func:`stars_batch_cdr` in Python (the reference)."""
    out: list[tuple[int, StarArrays] | None] = [None] * len(raws)
    groups: dict[int, tuple[_Layout, list[tuple[int, int, int, Any]]]] = {}
    for i, raw in enumerate(raws):
        buf = _plain_buffer(raw)
        if buf is None:
            continue
        head = _cloud_head(buf, expected_frame_id, max_points)
        if head is None:
            continue
        stamp_ns, n_points, layout, data_at = head
        data = memoryview(buf)[data_at:data_at + n_points * layout.dtype.itemsize]
        groups.setdefault(id(layout), (layout, []))[1].append((i, stamp_ns, n_points, data))
    for layout, members in groups.values():
        for i, stamp_ns, stars in _decode_group(layout, members, unit_tolerance):
            out[i] = (stamp_ns, stars)
    return out
