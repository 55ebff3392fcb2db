"""QoS profiles: rclpy offered QoS -> ``rosbags.interfaces.Qos``, and the rosbag2 metadata v9
form."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any


from startracker_align.bags.errors import BagError

_NS_PER_S: int = 1_000_000_000
_INT64_MAX: int = 2**63 - 1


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


def qos_metadata_v9(profiles: Sequence[Any]) -> list[dict[str, Any]]:
    from rosbags.rosbag2.metadata import dump_qos_v9

    return [dict(p) for p in dump_qos_v9(list(profiles))]
