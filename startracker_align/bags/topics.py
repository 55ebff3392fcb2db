"""Tracker topic discovery by name and type (contract: ``/<name>/attitude``, ``/<name>/stars``)."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass


from startracker_align.bags.errors import BagError
from startracker_align.core.names import TRACKER_NAME_PATTERN
from startracker_align.bags.serialization import ATTITUDE_MSGTYPE, STARS_MSGTYPE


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
