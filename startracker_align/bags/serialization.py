"""Message types and (de)serialization: rclpy CDR, the rosbags Jazzy typestore, RIHS01 hashes,
and the decoders of ``process`` (``builtin``, ``rclpy``, ``rosbags``)."""

from __future__ import annotations

import importlib
from functools import lru_cache
from typing import Any, Literal


from startracker_align.bags.errors import BagError

#: Message type of ``/<name>/attitude`` (contract).
ATTITUDE_MSGTYPE: str = 'geometry_msgs/msg/QuaternionStamped'
#: Message type of ``/<name>/stars`` (contract).
STARS_MSGTYPE: str = 'sensor_msgs/msg/PointCloud2'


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
