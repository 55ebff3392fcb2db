"""Decoders of ``process``, and the built-in CDR reader of the two tracker message types
(``QuaternionStamped``, ``PointCloud2``):
plain ``struct`` reads into read-only named tuples with the rclpy attribute names, no rclpy,
the cloud's ``data`` a zero-copy memoryview; anything not plain goes to rclpy."""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, NamedTuple


from startracker_align.bags.errors import BagError
from startracker_align.bags.serialization import ATTITUDE_MSGTYPE, STARS_MSGTYPE, deserialize


class CdrTime(NamedTuple):
    """``builtin_interfaces/msg/Time`` as decoded by :func:`decode_tracker_message`."""

    sec: int
    nanosec: int


class CdrHeader(NamedTuple):
    """``std_msgs/msg/Header`` as decoded by :func:`decode_tracker_message`."""

    stamp: CdrTime
    frame_id: str


class CdrQuaternion(NamedTuple):
    """``geometry_msgs/msg/Quaternion`` as decoded by :func:`decode_tracker_message`."""

    x: float
    y: float
    z: float
    w: float


class CdrQuaternionStamped(NamedTuple):
    """``geometry_msgs/msg/QuaternionStamped`` as decoded by :func:`decode_tracker_message`."""

    header: CdrHeader
    quaternion: CdrQuaternion


class CdrPointField(NamedTuple):
    """``sensor_msgs/msg/PointField`` as decoded by :func:`decode_tracker_message`."""

    name: str
    offset: int
    datatype: int
    count: int


class CdrPointCloud2(NamedTuple):
    """``sensor_msgs/msg/PointCloud2`` as decoded by :func:`decode_tracker_message`.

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


class _NotPlain(Exception):
    """Bytes the built-in reader leaves to rclpy (not plain CDR, truncated, odd values)."""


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
#: Encapsulation identifier (2nd byte of the CDR header) -> struct byte order: plain CDR only.
_CDR_ENCAPSULATION = {0x00: '>', 0x01: '<'}


def _cdr_string(buf: memoryview, pos: int, length: int) -> str:
    """A CDR string of ``length`` bytes (NUL included) at ``pos``; ASCII/UTF-8, no inner NUL."""
    end = pos + length
    if length < 1 or end > len(buf) or buf[end - 1] != 0:
        raise _NotPlain
    raw = bytes(buf[pos:end - 1])
    if b'\x00' in raw:
        raise _NotPlain
    try:
        return raw.decode('utf-8')
    except UnicodeDecodeError:
        raise _NotPlain from None


def _cdr_header(buf: memoryview, s: dict[str, struct.Struct]) -> tuple[CdrHeader, int]:
    """``std_msgs/Header`` at the start of the body; returns it and the position after it."""
    sec, nanosec, length = s['header'].unpack_from(buf, 0)
    frame_id = _cdr_string(buf, 12, length)
    return CdrHeader(CdrTime(sec, nanosec), frame_id), 12 + length


def _cdr_bool(buf: memoryview, pos: int) -> bool:
    value = buf[pos]  # IndexError past the end
    if value > 1:  # Fast-CDR refuses anything but 0 and 1
        raise _NotPlain
    return value == 1


def _decode_quaternion_stamped(buf: memoryview, s: dict[str, struct.Struct]) -> Any:
    header, pos = _cdr_header(buf, s)
    pos += -pos % 8
    return CdrQuaternionStamped(header, CdrQuaternion(*s['quat'].unpack_from(buf, pos)))


#: Recently decoded ``fields`` sections: ``{(byte order, count): [(section bytes, fields)]}``.
#: Every cloud of a tracker carries the same fields, so their bytes repeat; a section that
#: differs (other fields, or other uninitialised padding bytes) is decoded and remembered.
_FIELDS_CACHE: dict[tuple[str, int], list[tuple[bytes, tuple[CdrPointField, ...]]]] = {}
_FIELDS_CACHE_PER_KEY = 4


def _cdr_point_fields(
    buf: memoryview, start: int, n_fields: int, s: dict[str, struct.Struct]
) -> tuple[tuple[CdrPointField, ...], int]:
    """The ``fields`` sequence body (``n_fields`` PointField) at the 4-aligned ``start``."""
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


def _decode_pointcloud2(buf: memoryview, s: dict[str, struct.Struct]) -> Any:
    header, pos = _cdr_header(buf, s)
    pos += -pos % 4
    height, width, n_fields = s['u32x3'].unpack_from(buf, pos)
    pos += 12
    if n_fields > (len(buf) - pos) // 12:  # each field takes at least 12 bytes
        raise _NotPlain
    fields, pos = _cdr_point_fields(buf, pos, n_fields, s)
    is_bigendian = _cdr_bool(buf, pos)
    pos += 1
    pos += -pos % 4
    point_step, row_step, n_data = s['u32x3'].unpack_from(buf, pos)
    pos += 12
    end = pos + n_data
    if end >= len(buf):  # the data and then is_dense
        raise _NotPlain
    return CdrPointCloud2(header, height, width, tuple(fields), is_bigendian, point_step,
                          row_step, buf[pos:end], _cdr_bool(buf, end))


_BUILTIN_DECODERS = {
    ATTITUDE_MSGTYPE: _decode_quaternion_stamped,
    STARS_MSGTYPE: _decode_pointcloud2,
}

#: Message types :func:`decode_tracker_message` reads itself (others go to rclpy).
BUILTIN_DECODER_TYPES: tuple[str, ...] = tuple(_BUILTIN_DECODERS)


def decode_tracker_message(msgtype: str, cdr_bytes: bytes | memoryview) -> Any:
    """Decode a tracker message without rclpy: the fast path of the offline tools.

    ``geometry_msgs/msg/QuaternionStamped`` and ``sensor_msgs/msg/PointCloud2`` in plain CDR
    (little- or big-endian encapsulation) become :class:`CdrQuaternionStamped` /
    :class:`CdrPointCloud2`: read-only named tuples with the rclpy attribute names and the
    values rclpy would decode (``fields`` a tuple, ``data`` a memoryview into ``cdr_bytes``).
    Bytes of these types that this reader does not take as plain (other encapsulations,
    truncated buffers, strings that are not NUL-terminated UTF-8 without inner NUL, booleans
    other than 0/1), and every other type, are decoded by :func:`deserialize` with rclpy,
    which gives its own result or its error; trailing bytes (middleware alignment padding) are
    ignored, as rclpy ignores them.

    Raises:
        BagError: as :func:`deserialize` with ``decoder="rclpy"``.
    """
    decode = _BUILTIN_DECODERS.get(msgtype)
    if decode is not None and len(cdr_bytes) >= 4 and cdr_bytes[0] == 0:
        order = _CDR_ENCAPSULATION.get(cdr_bytes[1])
        if order is not None:
            try:
                return decode(memoryview(cdr_bytes)[4:], _CDR_STRUCTS[order])
            except (_NotPlain, struct.error, IndexError):
                pass
    return deserialize(msgtype, cdr_bytes, 'rclpy')


#: Decoders of :func:`startracker_align.offline.process.process_bag`: ``builtin`` (default) is
#: :func:`startracker_align.bags.decode_tracker_message` (this package's CDR reader of the two
#: tracker types, falling back to rclpy for anything else); ``rclpy`` and ``rosbags`` are
#: :func:`startracker_align.bags.deserialize`'s. All three give the same values, hence the same
#: estimates.
DECODERS: tuple[str, ...] = ('builtin', 'rclpy', 'rosbags')


def message_decoder(decoder: str) -> Callable[[str, Any], Any]:
    """``decode(msgtype, cdr_bytes) -> message`` for one of :data:`DECODERS`.

    Raises:
        BagError: unknown decoder.
    """
    if decoder == 'builtin':
        return decode_tracker_message
    if decoder in ('rclpy', 'rosbags'):
        return lambda msgtype, data: deserialize(msgtype, data, decoder)  # type: ignore[arg-type]
    raise BagError(f"unknown decoder {decoder!r}: expected one of {', '.join(DECODERS)}")
