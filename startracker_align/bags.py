"""rosbag2 bag I/O on the ``rosbags`` library: write and read Jazzy bags without DDS.

What this module guarantees:

* **Exact bytes.** :meth:`BagWriter.write` stores the CDR bytes it is given unchanged (the
  4-byte encapsulation header included, as ``rclpy.serialization.serialize_message`` and a raw
  subscription deliver them); :meth:`BagReader.messages` gives back the same bytes. CDR padding
  bytes are not canonical (Fast-CDR leaves them uninitialised), so two serializers may produce
  different bytes for the same message; only the decoded values are comparable across
  serializers.
* **Jazzy layout.** A bag is a directory ``<bag>/`` holding ``metadata.yaml`` and the storage
  files ``<bag>_0.mcap``, ``<bag>_1.mcap`` … (``.db3`` for sqlite3), the names ``ros2 bag
  record`` uses. ``metadata.yaml`` is rosbag2 metadata version 9, the version Jazzy's rosbag2
  (0.26) writes: ``offered_qos_profiles`` is a YAML *list* of profiles with lower-case policy
  names (``keep_last``, ``reliable`` …); inside each storage file (MCAP channel metadata,
  sqlite3 ``topics`` table) the same list is stored as a YAML *string*, as rosbag2 does.
  ``type_description_hash`` is the RIHS01 hash of the type (identical to the hash in the
  installed ``share/<pkg>/msg/<Type>.json``).
* **Splitting.** ``split_size_bytes`` / ``split_duration_s`` start a new storage file of the
  *same* bag when the next message would exceed the limit, as ``ros2 bag record
  --max-bag-size / --max-bag-duration`` do: one directory, one ``metadata.yaml`` listing every
  file in ``relative_file_paths`` and ``files``. Each file is produced by a
  ``rosbags.rosbag2.Writer`` in a staging directory and moved into the bag on roll-over; the
  combined ``metadata.yaml`` is written by this module (rosbags' Writer knows one file only).
  The size limit counts message payload bytes, not storage overhead.
* **Metadata always written.** :meth:`BagWriter.close` runs on normal exit *and* on
  exceptions (the context manager never aborts), so every message accepted by
  :meth:`BagWriter.write` is in the bag and ``metadata.yaml`` describes it.
* **Reading** (:func:`open_bag`) accepts a bag directory (mcap or sqlite3, detected from
  ``storage_identifier``) or a single ``.mcap`` / ``.db3`` file, yields messages in log-time
  order (heap-merged across split files) and turns every failure (missing path, not a bag,
  truncated or corrupt file, unknown storage, empty bag) into one :class:`BagError` with a
  one-line message.

Decoding: :func:`deserialize` turns CDR bytes into the rclpy message class, either with
``rclpy.serialization`` (``decoder="rclpy"``, the default) or with the pure-Python
``rosbags.typesys`` Jazzy typestore (``decoder="rosbags"``), whose result is converted field by
field into the same rclpy class, so downstream code sees identical objects either way.
:func:`decode_tracker_message` is the offline tools' fast path for the two tracker types
(``QuaternionStamped``, ``PointCloud2``): plain CDR read with ``struct`` into read-only named
tuples with the rclpy attribute names and values (the cloud's ``data`` a memoryview into the
CDR bytes, no copy), and everything it does not take as plain handed to rclpy.
"""

from __future__ import annotations

import heapq
import importlib
import os
import re
import shutil
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, NamedTuple

import yaml

from startracker_align.core.names import TRACKER_NAME_PATTERN

__all__ = [
    'ATTITUDE_MSGTYPE',
    'BagError',
    'BagMessage',
    'BagReader',
    'BagWriter',
    'BUILTIN_DECODER_TYPES',
    'CdrHeader',
    'CdrPointCloud2',
    'CdrPointField',
    'CdrQuaternion',
    'CdrQuaternionStamped',
    'CdrTime',
    'JAZZY_METADATA_VERSION',
    'STARS_MSGTYPE',
    'STORAGES',
    'TrackerTopics',
    'decode_tracker_message',
    'deserialize',
    'discover_trackers',
    'jazzy_typestore',
    'message_class',
    'open_bag',
    'qos_to_rosbags',
    'serialize',
    'type_description_hash',
]

Storage = Literal['mcap', 'sqlite3']

#: Storage identifiers understood by :class:`BagWriter` and :func:`open_bag`.
STORAGES: tuple[str, ...] = ('mcap', 'sqlite3')

#: rosbag2 metadata version written by Jazzy's rosbag2 (0.26.x) and by :class:`BagWriter`.
JAZZY_METADATA_VERSION: int = 9

#: Message type of ``/<name>/attitude`` (contract).
ATTITUDE_MSGTYPE: str = 'geometry_msgs/msg/QuaternionStamped'
#: Message type of ``/<name>/stars`` (contract).
STARS_MSGTYPE: str = 'sensor_msgs/msg/PointCloud2'

_STORAGE_SUFFIX: dict[str, str] = {'mcap': '.mcap', 'sqlite3': '.db3'}
_NS_PER_S: int = 1_000_000_000
_INT64_MAX: int = 2**63 - 1


class BagError(Exception):
    """A bag cannot be written or read; ``str(err)`` is one line naming the problem."""

    def __init__(self, message: str) -> None:
        super().__init__(' '.join(str(message).split()))


class BagMessage(NamedTuple):
    """One stored message: topic, type, the exact CDR bytes and the log time (ns)."""

    topic: str
    msgtype: str
    cdr_bytes: bytes
    log_time_ns: int


# --------------------------------------------------------------------------------------------
# Type information (rosbags Jazzy typestore) and (de)serialization
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def jazzy_typestore() -> Any:
    """The ``rosbags.typesys`` typestore of ROS 2 Jazzy's standard message types."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_description_hash(msgtype: str) -> str:
    """RIHS01 type hash of ``msgtype`` (e.g. ``"RIHS01_381add…"``), as rosbag2 stores it.

    Raises:
        BagError: ``msgtype`` is not a ROS 2 Jazzy standard type known to rosbags.
    """
    store = jazzy_typestore()
    if msgtype not in store.types:
        raise BagError(
            f'unknown message type {msgtype!r}: expected a ROS 2 Jazzy standard type '
            '(pkg/msg/Type)'
        )
    return str(store.hash_rihs01(msgtype))


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``msgtype`` (``"pkg/msg/Type"``).

    Raises:
        BagError: malformed name, or the Python package of the type is not installed.
    """
    parts = msgtype.split('/')
    if len(parts) != 3 or parts[1] != 'msg' or not all(parts):
        raise BagError(f"malformed message type {msgtype!r}: expected 'pkg/msg/Type'")
    try:
        module = importlib.import_module(f'{parts[0]}.msg')
        cls = getattr(module, parts[2])
    except (ImportError, AttributeError) as exc:
        raise BagError(f'message type {msgtype!r} is not installed: {exc}') from None
    return cls


def serialize(msg: Any) -> bytes:
    """CDR bytes of an rclpy message (``rclpy.serialization.serialize_message``)."""
    from rclpy.serialization import serialize_message

    return bytes(serialize_message(msg))


def deserialize(
    msgtype: str, cdr_bytes: bytes, decoder: Literal['rclpy', 'rosbags'] = 'rclpy'
) -> Any:
    """Decode CDR bytes of ``msgtype`` into an instance of its rclpy message class.

    Args:
        msgtype: ``"pkg/msg/Type"``.
        cdr_bytes: serialized message, encapsulation header included.
        decoder: ``"rclpy"`` (``rclpy.serialization.deserialize_message``) or ``"rosbags"``
            (pure-Python ``rosbags.typesys`` Jazzy typestore, converted field by field).

    Raises:
        BagError: unknown type or decoder, or bytes that do not decode as ``msgtype``.
    """
    cls = message_class(msgtype)
    if decoder == 'rclpy':
        from rclpy.serialization import deserialize_message

        try:
            return deserialize_message(bytes(cdr_bytes), cls)
        except Exception as exc:  # the C deserializer raises bare RuntimeError/ValueError
            raise BagError(f'cannot decode a {msgtype} message: {exc}') from None
    if decoder == 'rosbags':
        store = jazzy_typestore()
        if msgtype not in store.types:
            raise BagError(f'message type {msgtype!r} is unknown to the rosbags typestore')
        try:
            obj = store.deserialize_cdr(bytes(cdr_bytes), msgtype)
        except Exception as exc:  # rosbags raises struct.error, IndexError, ...
            raise BagError(f'cannot decode a {msgtype} message: {exc}') from None
        return _rosbags_to_rclpy(obj, cls)
    raise BagError(f"unknown decoder {decoder!r}: expected 'rclpy' or 'rosbags'")


def _rosbags_to_rclpy(obj: Any, cls: type) -> Any:
    """Copy a rosbags message dataclass into a new instance of the rclpy class ``cls``."""
    import array

    import numpy as np

    out = cls()
    for name in cls.get_fields_and_field_types():
        value = getattr(obj, name)
        current = getattr(out, name)
        if isinstance(current, array.array):  # unbounded/bounded primitive sequence
            arr = np.ascontiguousarray(value)
            setattr(out, name, array.array(current.typecode, arr.astype(current.typecode)))
        elif isinstance(current, np.ndarray):  # fixed-size primitive array
            setattr(out, name, np.asarray(value, dtype=current.dtype))
        elif isinstance(current, list):  # sequence of messages, strings or bools
            items = list(value)
            if items and hasattr(items[0], '__msgtype__'):
                sub_cls = message_class(items[0].__msgtype__)
                items = [_rosbags_to_rclpy(v, sub_cls) for v in items]
            elif isinstance(value, np.ndarray):
                items = value.tolist()
            setattr(out, name, items)
        elif hasattr(value, '__msgtype__'):  # nested message
            setattr(out, name, _rosbags_to_rclpy(value, type(current)))
        elif isinstance(current, bytes):  # 'byte' / 'char' fields
            setattr(out, name, bytes([int(value)]) if not isinstance(value, bytes) else value)
        else:  # scalar: bool, int, float, str
            setattr(out, name, type(current)(value))
    return out


# --------------------------------------------------------------------------------------------
# Built-in reader of the two tracker message types (no rclpy, zero-copy)
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# QoS profiles
# --------------------------------------------------------------------------------------------


def _split_ns(total_ns: int) -> Any:
    from rosbags.interfaces import QosTime

    total_ns = min(max(int(total_ns), 0), _INT64_MAX)
    return QosTime(total_ns // _NS_PER_S, total_ns % _NS_PER_S)


def qos_to_rosbags(profile: Any) -> Any:
    """Convert one offered QoS profile into a ``rosbags.interfaces.Qos``.

    Accepts a ``rosbags.interfaces.Qos`` (returned as is), an ``rclpy.qos.QoSProfile`` (as
    ``get_publishers_info_by_topic`` reports it; durations via ``.nanoseconds``) or a mapping in
    rosbag2's metadata layout (policy names like ``"keep_last"`` or rmw enum integers; times as
    ``{"sec", "nsec"}``).

    Raises:
        BagError: the profile has none of these shapes or an unknown policy value.
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    if isinstance(profile, Qos):
        return profile

    def policy(enum: Any, value: Any, what: str) -> Any:
        try:
            if isinstance(value, str):
                return enum[value.upper()]
            return enum(int(value))
        except (KeyError, ValueError, TypeError):
            names = ', '.join(m.name.lower() for m in enum)
            raise BagError(f'unknown QoS {what} {value!r}: expected one of {names}') from None

    if isinstance(profile, Mapping):
        try:

            def qtime(key: str) -> Any:
                t = profile.get(key, {'sec': 0, 'nsec': 0})
                return QosTime(int(t['sec']), int(t['nsec']))

            return Qos(
                policy(QosHistory, profile.get('history', 0), 'history'),
                int(profile.get('depth', 0)),
                policy(QosReliability, profile.get('reliability', 0), 'reliability'),
                policy(QosDurability, profile.get('durability', 0), 'durability'),
                qtime('deadline'),
                qtime('lifespan'),
                policy(QosLiveliness, profile.get('liveliness', 0), 'liveliness'),
                qtime('liveliness_lease_duration'),
                bool(profile.get('avoid_ros_namespace_conventions', False)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BagError(f'malformed QoS mapping {dict(profile)!r}: {exc}') from None
    try:
        return Qos(
            policy(QosHistory, profile.history, 'history'),
            int(profile.depth),
            policy(QosReliability, profile.reliability, 'reliability'),
            policy(QosDurability, profile.durability, 'durability'),
            _split_ns(profile.deadline.nanoseconds),
            _split_ns(profile.lifespan.nanoseconds),
            policy(QosLiveliness, profile.liveliness, 'liveliness'),
            _split_ns(profile.liveliness_lease_duration.nanoseconds),
            bool(profile.avoid_ros_namespace_conventions),
        )
    except AttributeError:
        raise BagError(
            f'cannot use {type(profile).__name__} as a QoS profile: expected rclpy QoSProfile, '
            'rosbags Qos or a mapping'
        ) from None


def _qos_v9(profiles: Sequence[Any]) -> list[dict[str, Any]]:
    from rosbags.rosbag2.metadata import dump_qos_v9

    return [dict(p) for p in dump_qos_v9(list(profiles))]


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: list[Any]
    type_hash: str
    message_count: int = 0


@dataclass
class _FileInfo:
    path: str
    start_ns: int = _INT64_MAX
    end_ns: int = 0
    message_count: int = 0
    payload_bytes: int = 0

    def as_metadata(self) -> dict[str, Any]:
        start = self.start_ns if self.message_count else 0
        return {
            'path': self.path,
            'starting_time': {'nanoseconds_since_epoch': start},
            'duration': {'nanoseconds': max(0, self.end_ns - start) if self.message_count else 0},
            'message_count': self.message_count,
        }


@dataclass
class _Part:
    writer: Any
    staging_dir: Path
    info: _FileInfo
    connections: dict[str, Any] = field(default_factory=dict)


class BagWriter:
    """Write a rosbag2 (Jazzy, metadata v9) bag; use as a context manager.

    Args:
        path: bag directory to create; must not exist.
        storage: ``"mcap"`` (default, as Jazzy) or ``"sqlite3"``.
        split_size_bytes: start a new storage file before the payload bytes of the current one
            would exceed this (> 0); ``None`` = no size limit.
        split_duration_s: start a new storage file when a message's log time is this many
            seconds (> 0) or more after the first message of the current file; ``None`` = no
            duration limit.
        ros_distro: value of ``ros_distro`` in ``metadata.yaml``; default ``$ROS_DISTRO`` or
            ``"jazzy"`` (rosbag2 also takes it from ``ROS_DISTRO``).

    Raises:
        BagError: unknown storage, non-positive split limit, or ``path`` exists.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        storage: Storage = 'mcap',
        split_size_bytes: int | None = None,
        split_duration_s: float | None = None,
        *,
        ros_distro: str | None = None,
    ) -> None:
        if storage not in _STORAGE_SUFFIX:
            raise BagError(f"unknown storage {storage!r}: expected one of {', '.join(STORAGES)}")
        if split_size_bytes is not None and not split_size_bytes > 0:
            raise BagError(f'split_size_bytes must be > 0 or None, got {split_size_bytes!r}')
        if split_duration_s is not None and not split_duration_s > 0:
            raise BagError(f'split_duration_s must be > 0 or None, got {split_duration_s!r}')
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f'bag path {str(self.path)!r} exists already; not overwriting')
        self.storage: str = storage
        self.split_size_bytes = None if split_size_bytes is None else int(split_size_bytes)
        self.split_duration_ns = (
            None if split_duration_s is None else int(round(split_duration_s * _NS_PER_S))
        )
        self.ros_distro = ros_distro or os.environ.get('ROS_DISTRO') or 'jazzy'
        self._topics: dict[str, _Topic] = {}
        self._files: list[_FileInfo] = []
        self._part: _Part | None = None
        self._opened = False
        self._closed = False

    # -- context manager ----------------------------------------------------------------------

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> Literal[False]:
        # Close even on an exception: every message accepted so far stays in the bag.
        self.close()
        return False

    # -- public API -----------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """``True`` between :meth:`open` and :meth:`close`."""
        return self._opened and not self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far (all topics, all files)."""
        return sum(t.message_count for t in self._topics.values())

    @property
    def payload_bytes(self) -> int:
        """CDR payload bytes written so far (all files)."""
        return sum(f.payload_bytes for f in self._all_files())

    @property
    def topic_message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {name: t.message_count for name, t in self._topics.items()}

    @property
    def file_count(self) -> int:
        """Storage files started so far."""
        return len(self._all_files())

    def open(self) -> None:
        """Create the bag directory and the first storage file."""
        if self._opened:
            raise BagError(f'bag {str(self.path)!r} is already open')
        try:
            self.path.mkdir(parents=True)
        except FileExistsError:
            raise BagError(
                f'bag path {str(self.path)!r} exists already; not overwriting'
            ) from None
        except OSError as exc:
            raise BagError(f'cannot create bag directory {str(self.path)!r}: {exc}') from None
        self._opened = True
        self._start_part()

    def add_topic(
        self,
        name: str,
        msgtype: str,
        offered_qos: Sequence[Any] | None = None,
        *,
        type_hash: str | None = None,
    ) -> None:
        """Register a topic before writing to it.

        Args:
            name: absolute topic name, e.g. ``"/st1/attitude"``.
            msgtype: ``"pkg/msg/Type"``; must be a Jazzy standard type (its message definition
                and hash come from the rosbags typestore).
            offered_qos: publisher QoS profiles (see :func:`qos_to_rosbags`); ``None`` = none.
            type_hash: RIHS01 hash reported by the publishers; must equal the typestore's.

        Raises:
            BagError: writer not open, bad name, unknown type, a hash mismatch, or ``name``
                already registered with another type.
        """
        self._check_open()
        if not isinstance(name, str) or not name.startswith('/') or name.endswith('/'):
            raise BagError(f"topic name must be absolute like '/ns/topic', got {name!r}")
        known_hash = type_description_hash(msgtype)
        if type_hash and type_hash != known_hash:
            raise BagError(
                f'topic {name}: type hash {type_hash} of {msgtype} differs from the Jazzy '
                f'definition {known_hash}'
            )
        qos = [qos_to_rosbags(p) for p in (offered_qos or [])]
        if name in self._topics:
            if self._topics[name].msgtype != msgtype:
                raise BagError(
                    f'topic {name} already registered with type {self._topics[name].msgtype}, '
                    f'got {msgtype}'
                )
            return
        topic = _Topic(name, msgtype, qos, known_hash)
        self._topics[name] = topic
        assert self._part is not None
        self._add_connection(self._part, topic)

    def set_offered_qos(self, name: str, offered_qos: Sequence[Any]) -> None:
        """Replace the offered QoS profiles of topic ``name`` recorded in ``metadata.yaml``.

        For publishers that appear after :meth:`add_topic`. The per-file copies (MCAP channel
        metadata, sqlite3 ``topics`` table) of storage files already started keep the profiles
        known when the file was started.

        Raises:
            BagError: unknown topic or profile.
        """
        if name not in self._topics:
            raise BagError(f'topic {name!r} was not added; call add_topic first')
        self._topics[name].qos = [qos_to_rosbags(p) for p in offered_qos]

    def offered_qos(self, name: str) -> list[Any]:
        """The offered QoS profiles of topic ``name`` (``rosbags.interfaces.Qos``)."""
        if name not in self._topics:
            raise BagError(f'topic {name!r} was not added; call add_topic first')
        return list(self._topics[name].qos)

    def has_topic(self, name: str) -> bool:
        """``True`` if ``name`` was registered with :meth:`add_topic`."""
        return name in self._topics

    def write(
        self, topic: str, cdr_bytes: bytes | bytearray | memoryview, log_time_ns: int
    ) -> None:
        """Store one message: the exact bytes, with the given log time.

        Args:
            topic: a topic registered with :meth:`add_topic`.
            cdr_bytes: serialized message (CDR with encapsulation header), stored unchanged.
            log_time_ns: log (receive) time, integer nanoseconds since the epoch, >= 0.

        Raises:
            BagError: writer not open, unknown topic, non-bytes data or bad log time.
        """
        self._check_open()
        if topic not in self._topics:
            raise BagError(f'topic {topic!r} was not added; call add_topic first')
        if not isinstance(cdr_bytes, (bytes, bytearray, memoryview)):
            raise BagError(f'cdr_bytes must be bytes, got {type(cdr_bytes).__name__}')
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int):
            raise BagError(f'log_time_ns must be an int (ns), got {type(log_time_ns).__name__}')
        if not 0 <= log_time_ns <= _INT64_MAX:
            raise BagError(f'log_time_ns must be in [0, 2^63), got {log_time_ns}')
        data = bytes(cdr_bytes)
        if self._should_split(len(data), log_time_ns):
            self._roll()
        part = self._part
        assert part is not None
        try:
            part.writer.write(part.connections[topic], log_time_ns, data)
        except Exception as exc:
            raise BagError(f'cannot write to bag {str(self.path)!r}: {exc}') from None
        info = part.info
        info.message_count += 1
        info.payload_bytes += len(data)
        info.start_ns = min(info.start_ns, log_time_ns)
        info.end_ns = max(info.end_ns, log_time_ns)
        self._topics[topic].message_count += 1

    def close(self) -> None:
        """Finish the current storage file and write ``metadata.yaml``; idempotent."""
        if not self._opened or self._closed:
            return
        self._closed = True
        try:
            self._finish_part()
        finally:
            self._write_metadata()

    # -- internals ------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if not self._opened:
            raise BagError(f"bag {str(self.path)!r} is not open; use 'with BagWriter(...)'")
        if self._closed:
            raise BagError(f'bag {str(self.path)!r} is closed')

    def _all_files(self) -> list[_FileInfo]:
        return self._files + ([self._part.info] if self._part is not None else [])

    def _should_split(self, size: int, log_time_ns: int) -> bool:
        assert self._part is not None
        info = self._part.info
        if info.message_count == 0:
            return False
        if self.split_size_bytes is not None and info.payload_bytes + size > self.split_size_bytes:
            return True
        return (
            self.split_duration_ns is not None
            and log_time_ns - info.start_ns >= self.split_duration_ns
        )

    def _start_part(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        index = len(self._files)
        stem = f'{self.path.name}_{index}'
        staging = self.path / stem
        plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
        writer = Writer(staging, version=JAZZY_METADATA_VERSION, storage_plugin=plugin)
        try:
            writer.open()
        except Exception as exc:
            raise BagError(f'cannot create storage file in {str(self.path)!r}: {exc}') from None
        part = _Part(writer, staging, _FileInfo(stem + _STORAGE_SUFFIX[self.storage]))
        self._part = part
        for topic in self._topics.values():
            self._add_connection(part, topic)

    def _add_connection(self, part: _Part, topic: _Topic) -> None:
        try:
            part.connections[topic.name] = part.writer.add_connection(
                topic.name,
                topic.msgtype,
                typestore=jazzy_typestore(),
                offered_qos_profiles=topic.qos,
            )
        except Exception as exc:
            raise BagError(f'cannot add topic {topic.name} to the bag: {exc}') from None

    def _finish_part(self) -> None:
        part, self._part = self._part, None
        if part is None:
            return
        self._files.append(part.info)
        part.writer.close()
        produced = part.staging_dir / part.info.path
        produced.replace(self.path / part.info.path)
        shutil.rmtree(part.staging_dir)

    def _roll(self) -> None:
        self._finish_part()
        self._start_part()

    def _write_metadata(self) -> None:
        files = [f for f in self._files]
        counted = [f for f in files if f.message_count]
        start = min((f.start_ns for f in counted), default=0)
        end = max((f.end_ns for f in counted), default=0)
        info = {
            'version': JAZZY_METADATA_VERSION,
            'storage_identifier': self.storage,
            'duration': {'nanoseconds': max(0, end - start)},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(f.message_count for f in files),
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': t.name,
                        'type': t.msgtype,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': _qos_v9(t.qos),
                        'type_description_hash': t.type_hash,
                    },
                    'message_count': t.message_count,
                }
                for t in self._topics.values()
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [f.path for f in files],
            'files': [f.as_metadata() for f in files],
            'custom_data': None,
            'ros_distro': self.ros_distro,
        }
        text = yaml.safe_dump(
            {'rosbag2_bagfile_information': info}, sort_keys=False, default_flow_style=False
        )
        tmp = self.path / 'metadata.yaml.tmp'
        tmp.write_text(text, encoding='utf-8')
        tmp.replace(self.path / 'metadata.yaml')


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    text = ' '.join(str(exc).split())
    return text or type(exc).__name__


class BagReader:
    """An open bag (see :func:`open_bag`); use as a context manager or call :meth:`close`.

    Attributes:
        path: the bag directory or storage file.
        storage: ``"mcap"`` or ``"sqlite3"``.
        topics: ``{topic: msgtype}`` of every topic in the bag.
        message_counts: ``{topic: count}`` as the bag's metadata states.
        message_count: total messages.
        start_time_ns: log time of the first message.
        duration_ns: log time of the last message minus that of the first.
        metadata_version: rosbag2 metadata version (``None`` for a bare storage file).
        ros_distro: ``ros_distro`` from the metadata, if any.
        files: storage file names (one, or several for a split bag).
    """

    def __init__(self, path: Path, allow_empty: bool) -> None:
        from rosbags.rosbag2 import Reader

        self.path = path
        self._readers: list[Any] = []
        self.metadata_version: int | None = None
        self.files: list[str] = []
        try:
            self._meta = self._read_metadata_file(path) if path.is_dir() else None
            if self._meta is not None:
                self.metadata_version = int(self._meta.get('version', 0)) or None
                storage = self._meta.get('storage_identifier')
                if storage not in STORAGES:
                    raise BagError(
                        f'unknown storage {storage!r} in {str(path)!r}: expected one of '
                        f"{', '.join(STORAGES)}"
                    )
                self.storage: str = str(storage)
            else:
                suffix = {'.mcap': 'mcap', '.db3': 'sqlite3'}.get(path.suffix)
                if suffix is None:
                    raise BagError(
                        f'not a rosbag2 bag: {str(path)!r} is neither a bag directory nor a '
                        '.mcap/.db3 file'
                    )
                self.storage = suffix
            main = Reader(path)
            main.open()
            self._readers.append(main)
            self._main = main
            self.topics: dict[str, str] = {}
            self.message_counts: dict[str, int] = {}
            for conn in main.connections:
                if conn.topic in self.topics and self.topics[conn.topic] != conn.msgtype:
                    raise BagError(
                        f'topic {conn.topic} has two types in the bag: '
                        f'{self.topics[conn.topic]} and {conn.msgtype}'
                    )
                self.topics[conn.topic] = conn.msgtype
                self.message_counts[conn.topic] = (
                    self.message_counts.get(conn.topic, 0) + conn.msgcount
                )
            self.message_count: int = int(main.message_count)
            self.start_time_ns: int = int(main.start_time) if self.message_count else 0
            self.duration_ns: int = max(0, int(main.duration) - 1) if self.message_count else 0
            self.ros_distro: str | None = main.ros_distro
            if self._meta is not None:
                self.files = [Path(p).name for p in self._meta.get('relative_file_paths', [])]
            else:
                self.files = [path.name]
            if not allow_empty and self.message_count == 0:
                raise BagError(f'bag {str(path)!r} is empty (no messages)')
            self._file_readers = self._open_file_readers()
        except BagError:
            self.close()
            raise
        except FileNotFoundError as exc:
            self.close()
            raise BagError(f'not a rosbag2 bag: {_one_line(exc)}') from None
        except OSError as exc:  # permissions, I/O errors: the file itself may be fine
            self.close()
            raise BagError(f'cannot read bag {str(path)!r}: {_one_line(exc)}') from None
        except Exception as exc:  # rosbags ReaderError, sqlite3.DatabaseError, struct.error ...
            self.close()
            raise BagError(
                f'cannot read bag {str(path)!r}, truncated or corrupt: {_one_line(exc)}'
            ) from None

    @staticmethod
    def _read_metadata_file(path: Path) -> dict[str, Any]:
        meta_path = path / 'metadata.yaml'
        if not meta_path.is_file():
            raise BagError(f'not a rosbag2 bag: {str(path)!r} has no metadata.yaml')
        try:
            doc = yaml.safe_load(meta_path.read_text(encoding='utf-8'))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise BagError(f'corrupt bag metadata {str(meta_path)!r}: {_one_line(exc)}') from None
        info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
        if not isinstance(info, dict):
            raise BagError(
                f"not a rosbag2 bag: {str(meta_path)!r} lacks 'rosbag2_bagfile_information'"
            )
        return info

    def _open_file_readers(self) -> list[Any]:
        """Per-file readers for a multi-file bag (heap-merged by log time), else ``[]``."""
        from rosbags.rosbag2 import Reader

        if self._meta is None or len(self.files) < 2 or self._main.compression_mode:
            return []
        readers = []
        for name in self.files:
            reader = Reader(self.path / name)
            reader.open()
            self._readers.append(reader)
            readers.append(reader)
        return readers

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> Literal[False]:
        self.close()
        return False

    def close(self) -> None:
        """Close every storage file; idempotent."""
        readers, self._readers = self._readers, []
        for reader in readers:
            try:
                reader.close()
            except Exception:  # closing a half-opened reader must not mask the real error
                pass

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Yield the bag's messages in log-time order (stable for equal times).

        Args:
            topics: restrict to these topics (unknown names are an error); ``None`` = all.

        Raises:
            BagError: unknown topic, or the storage is truncated or corrupt (also detected
                when fewer messages can be read than the metadata promises).
        """
        if not self._readers:
            raise BagError(f'bag {str(self.path)!r} is closed')
        wanted = set(self.topics) if topics is None else set(topics)
        if unknown := sorted(wanted - set(self.topics)):
            raise BagError(f"topics not in the bag: {', '.join(unknown)}")
        sources = self._file_readers or [self._main]
        expected = sum(self.message_counts[t] for t in wanted)
        read = 0
        try:
            streams = [
                self._stream(reader, wanted, index) for index, reader in enumerate(sources)
            ]
            for _, _, _, msg in heapq.merge(*streams):
                read += 1
                yield msg
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f'corrupt bag {str(self.path)!r}: {_one_line(exc)}') from None
        if self._meta is not None and read < expected:
            raise BagError(
                f'truncated bag {str(self.path)!r}: read {read} of {expected} messages the '
                'metadata lists'
            )

    @staticmethod
    def _stream(
        reader: Any, wanted: set[str], index: int
    ) -> Iterator[tuple[int, int, int, BagMessage]]:
        conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:
            return
        for seq, (conn, timestamp, data) in enumerate(reader.messages(connections=conns)):
            msg = BagMessage(conn.topic, conn.msgtype, bytes(data), int(timestamp))
            yield (int(timestamp), index, seq, msg)

    def offered_qos(self, topic: str) -> list[Any]:
        """Offered QoS profiles of ``topic`` as ``rosbags.interfaces.Qos`` (may be empty)."""
        if topic not in self.topics:
            raise BagError(f'topic {topic!r} is not in the bag')
        for conn in self._main.connections:
            if conn.topic == topic:
                return list(conn.ext.offered_qos_profiles)
        return []

    def type_hash(self, topic: str) -> str:
        """RIHS01 type hash stored for ``topic`` (``""`` if the bag has none)."""
        if topic not in self.topics:
            raise BagError(f'topic {topic!r} is not in the bag')
        return next((str(c.digest) for c in self._main.connections if c.topic == topic), '')


def open_bag(path: str | os.PathLike[str], *, allow_empty: bool = False) -> BagReader:
    """Open a rosbag2 bag (directory with ``metadata.yaml``, or a bare ``.mcap``/``.db3``).

    Args:
        path: bag directory or storage file.
        allow_empty: accept a bag without messages (default: :class:`BagError`).

    Raises:
        BagError: missing path, not a bag, truncated/corrupt storage, unknown storage, empty
            bag; the message is one line and names the path.
    """
    p = Path(path)
    if not p.exists():
        raise BagError(f'bag not found: {str(p)!r} does not exist')
    return BagReader(p, allow_empty)


# --------------------------------------------------------------------------------------------
# Tracker topic discovery (contract: /<name>/attitude, /<name>/stars)
# --------------------------------------------------------------------------------------------

#: ``/<name>/attitude`` or ``/<name>/stars``, ``<name>`` by the one tracker-name rule.
_TRACKER_TOPIC = re.compile(rf'^/(?P<name>{TRACKER_NAME_PATTERN})/(?P<kind>attitude|stars)$')


@dataclass(frozen=True)
class TrackerTopics:
    """The two topics of one star tracker ``name``."""

    name: str
    attitude_topic: str
    stars_topic: str


def discover_trackers(
    topic_types: Mapping[str, str | None] | Iterable[tuple[str, Sequence[str] | str]],
    required: Iterable[str] | None = None,
) -> dict[str, TrackerTopics]:
    """Find star trackers by topic NAME and TYPE.

    A tracker ``<name>`` is found when ``/<name>/attitude`` has type
    ``geometry_msgs/msg/QuaternionStamped`` and ``/<name>/stars`` has type
    ``sensor_msgs/msg/PointCloud2``.

    Args:
        topic_types: ``{topic: msgtype}`` (as :attr:`BagReader.topics`) or
            ``[(topic, [msgtype, ...]), ...]`` (as ``Node.get_topic_names_and_types()``).
        required: tracker names that must be present; ``None`` = no requirement.

    Returns:
        ``{name: TrackerTopics}`` sorted by name.

    Raises:
        BagError: a required tracker lacks a topic, or one of its topics has the wrong type.
    """
    if isinstance(topic_types, Mapping):
        types: dict[str, set[str]] = {t: {m} if m else set() for t, m in topic_types.items()}
    else:
        types = {}
        for topic, msgtypes in topic_types:
            types.setdefault(topic, set()).update(
                [msgtypes] if isinstance(msgtypes, str) else msgtypes
            )
    expected = {'attitude': ATTITUDE_MSGTYPE, 'stars': STARS_MSGTYPE}
    found: dict[str, dict[str, str]] = {}
    for topic, msgtypes in types.items():
        m = _TRACKER_TOPIC.match(topic)
        if m and expected[m['kind']] in msgtypes:
            found.setdefault(m['name'], {})[m['kind']] = topic
    result = {
        name: TrackerTopics(name, kinds['attitude'], kinds['stars'])
        for name, kinds in sorted(found.items())
        if len(kinds) == 2
    }
    for name in required or ():
        if name in result:
            continue
        for kind, msgtype in expected.items():
            topic = f'/{name}/{kind}'
            if topic not in types:
                raise BagError(f'missing topic {topic} ({msgtype}) of tracker {name!r}')
            if msgtype not in types[topic]:
                got = ', '.join(sorted(types[topic])) or 'unknown'
                raise BagError(f'topic {topic} has type {got}, expected {msgtype}')
    return result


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
