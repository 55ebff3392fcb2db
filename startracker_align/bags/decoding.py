"""Decoders of ``process``, and the built-in CDR reader of the two tracker message types
(``QuaternionStamped``, ``PointCloud2``): ``msg_adapters.wire``'s plain ``struct`` reads into
read-only named tuples with the rclpy attribute names, no rclpy, the cloud's ``data`` a
zero-copy memoryview; anything not plain goes to rclpy."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from msg_adapters.wire import (
    CdrHeader,
    CdrPointCloud2,
    CdrPointField,
    CdrQuaternion,
    CdrQuaternionStamped,
    CdrTime,
    NotPlainCdr,
    read_pointcloud2,
    read_quaternion_stamped,
)
from startracker_align.bags.errors import BagError
from startracker_align.bags.serialization import ATTITUDE_MSGTYPE, STARS_MSGTYPE, deserialize

__all__ = [
    'BUILTIN_DECODER_TYPES', 'CdrHeader', 'CdrPointCloud2', 'CdrPointField', 'CdrQuaternion',
    'CdrQuaternionStamped', 'CdrTime', 'DECODERS', 'decode_tracker_message', 'message_decoder',
]

#: The plain CDR readers (``msg_adapters.wire``) of the tracker types.
_BUILTIN_DECODERS: dict[str, Callable[[bytes | memoryview], Any]] = {
    ATTITUDE_MSGTYPE: read_quaternion_stamped,
    STARS_MSGTYPE: read_pointcloud2,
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
    read = _BUILTIN_DECODERS.get(msgtype)
    if read is not None:
        try:
            return read(cdr_bytes)
        except NotPlainCdr:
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
