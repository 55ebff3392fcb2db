"""``bag_record``: record the contract's topics into a rosbag2 (Jazzy) bag, exact CDR bytes.

Usage::

    ros2 run startracker_align bag_record [-o BAG] [--storage mcap|sqlite3] [TOPIC ...]
        [--all] [--max-bag-size BYTES] [--max-bag-duration S]
        [--discovery-period-s S] [--progress-period-s S]

Without topics it records what the contract defines, found on the graph by name and type and
re-discovered every ``--discovery-period-s``: ``/<name>/attitude``
(``geometry_msgs/msg/QuaternionStamped``) and ``/<name>/stars``
(``sensor_msgs/msg/PointCloud2``) of every tracker, every ``/alignment/...`` topic and
``/diagnostics``. Given topics are recorded as soon as they appear; ``--all`` records every
topic.

Subscriptions are raw (``raw=True``): the bytes the middleware delivered are written unchanged
(between processes Fast DDS pads the serialized payload with 0..3 zero bytes to a multiple of
4; ``ros2 bag record`` stores the same bytes, and every CDR reader ignores the padding).
The log time of a message is its receive time (``received_timestamp`` of the message info,
system clock, ns). Each subscription adopts the publishers' reliability and durability (best
effort if any publisher is best effort, transient local only if all are), as ``ros2 bag record``
does; the publishers' offered QoS profiles and type hash go into the bag's metadata. On
SIGINT/SIGTERM (any number of them, ``nodes/_main.py``) the executor stops between two
callbacks, the bag is closed with further signals ignored and ``metadata.yaml`` written: every
message received is in the bag. A process killed outright
(SIGKILL, power loss) leaves the storage file being written without its index (MCAP) or
uncommitted (sqlite3: the rosbags writer commits when the file is closed); split files
(``--max-bag-size`` / ``--max-bag-duration``) bound what such a crash can lose.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from datetime import datetime
import re
import sys
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from startracker_align.bags import (
    ATTITUDE_MSGTYPE,
    STARS_MSGTYPE,
    STORAGES,
    BagError,
    BagWriter,
    message_class,
    qos_to_rosbags,
)
from startracker_align.core.names import TRACKER_NAME_PATTERN
from startracker_align.nodes._argtypes import positive_float, positive_int
from startracker_align.nodes._main import Failure, run_node

#: Depth of each recording subscription: room for bursts while the bag is being written.
SUBSCRIPTION_DEPTH = 1000

_TRACKER_TOPIC = re.compile(rf'^/{TRACKER_NAME_PATTERN}/(attitude|stars)$')
_TRACKER_TYPES = {'attitude': ATTITUDE_MSGTYPE, 'stars': STARS_MSGTYPE}


def is_contract_topic(topic: str, msgtype: str) -> bool:
    """``True`` for the topics recorded by default (see module docstring)."""
    m = _TRACKER_TOPIC.match(topic)
    if m:
        return _TRACKER_TYPES[m.group(1)] == msgtype
    return topic.startswith('/alignment/') or topic == '/diagnostics'


def select_topics(
    names_and_types: Iterable[tuple[str, Sequence[str]]],
    explicit: Sequence[str] = (),
    record_all: bool = False,
) -> tuple[dict[str, str], list[str]]:
    """Choose the topics to record from a graph snapshot.

    Args:
        names_and_types: ``Node.get_topic_names_and_types()``.
        explicit: topic names asked for on the command line (``[]`` = contract topics).
        record_all: record every topic.

    Returns:
        ``({topic: msgtype}, problems)``: topics to record, and one line per topic skipped
        because it has several types (a bag topic has one type).
    """
    wanted = set(explicit)
    chosen: dict[str, str] = {}
    problems: list[str] = []
    for topic, types in names_and_types:
        types = list(types)
        if record_all or topic in wanted:
            pass
        elif wanted or not any(is_contract_topic(topic, t) for t in types):
            continue
        if len(types) != 1:
            problems.append(f'{topic}: skipped, it has {len(types)} types {types}')
            continue
        chosen[topic] = types[0]
    return chosen, problems


def subscription_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """Subscription QoS compatible with every offered profile (depth ``SUBSCRIPTION_DEPTH``)."""
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered)
    transient = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def default_bag_name(now: datetime | None = None) -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS``, the name ``ros2 bag record`` uses."""
    return (now or datetime.now()).strftime('rosbag2_%Y_%m_%d-%H_%M_%S')


class BagRecord(Node):
    """Discover topics, subscribe raw, write every received message to a :class:`BagWriter`."""

    def __init__(self, args: argparse.Namespace, **node_kwargs: Any) -> None:
        super().__init__('bag_record', **node_kwargs)
        self._explicit: list[str] = list(args.topics)
        self._record_all: bool = bool(args.all)
        self._writer = BagWriter(
            args.output,
            args.storage,
            split_size_bytes=args.max_bag_size,
            split_duration_s=args.max_bag_duration,
        )
        self._writer.open()
        self._recorded_subs: dict[str, Any] = {}
        self._reported_problems: set[str] = set()
        self._failed = False
        self.get_logger().info(
            f'recording to {self._writer.path} ({args.storage}); topics: '
            + (', '.join(self._explicit) or ('all' if self._record_all else 'contract topics'))
        )
        self.discover()
        self._discovery_timer = self.create_timer(args.discovery_period_s, self.discover)
        self._progress_timer = self.create_timer(args.progress_period_s, self.report_progress)

    @property
    def failed(self) -> bool:
        """``True`` once a write failed: recording stops."""
        return self._failed

    @property
    def writer(self) -> BagWriter:
        """The bag being written."""
        return self._writer

    def discover(self) -> None:
        """Subscribe to newly appeared topics; refresh the offered QoS of recorded ones."""
        chosen, problems = select_topics(
            self.get_topic_names_and_types(), self._explicit, self._record_all
        )
        for line in problems:
            if line not in self._reported_problems:
                self._reported_problems.add(line)
                self.get_logger().warning(line)
        for topic, msgtype in chosen.items():
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only subscribers so far: their QoS says nothing about the data
            offered = [p.qos_profile for p in publishers]
            if topic in self._recorded_subs:
                self._refresh_offered_qos(topic, offered)
                continue
            try:
                cls = message_class(msgtype)
                self._writer.add_topic(topic, msgtype, offered)
            except BagError as exc:
                if topic not in self._reported_problems:
                    self._reported_problems.add(topic)
                    self.get_logger().warning(f'{topic}: not recorded: {exc}')
                continue
            self._recorded_subs[topic] = self.create_subscription(
                cls,
                topic,
                self._make_callback(topic),
                subscription_qos(offered),
                raw=True,
            )
            self.get_logger().info(f'subscribed to {topic} [{msgtype}]')

    def _refresh_offered_qos(self, topic: str, offered: Sequence[QoSProfile]) -> None:
        """Record the profiles of publishers that appeared later; warn about incompatible ones."""
        known = self._writer.offered_qos(topic)
        new = [q for q in dict.fromkeys(qos_to_rosbags(p) for p in offered) if q not in known]
        if not new:
            return
        self._writer.set_offered_qos(topic, known + new)
        sub_qos = self._recorded_subs[topic].qos_profile
        if sub_qos.reliability == ReliabilityPolicy.RELIABLE and any(
            q.reliability.name == 'BEST_EFFORT' for q in new
        ):
            self.get_logger().warning(
                f'{topic}: a best-effort publisher appeared after subscribing reliable; '
                'its messages are not recorded (restart bag_record to include it)'
            )

    def _make_callback(self, topic: str):
        def on_message(data: bytes, info: dict[str, Any]) -> None:
            if self._failed:
                return
            log_time_ns = int(info.get('received_timestamp', 0)) or self._now_ns()
            try:
                self._writer.write(topic, data, log_time_ns)
            except BagError as exc:
                self._failed = True  # run_node stops before the next callback: exit 1
                self.get_logger().error(f'stopping: {exc}')

        return on_message

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def progress_line(self) -> str:
        """One line: messages per topic, payload MB, files."""
        counts = self._writer.topic_message_counts
        per_topic = ', '.join(f'{t} {n}' for t, n in sorted(counts.items())) or 'no topics yet'
        return (
            f'recorded {self._writer.message_count} messages, '
            f'{self._writer.payload_bytes / 1e6:.2f} MB in {self._writer.file_count} file(s): '
            f'{per_topic}'
        )

    def report_progress(self) -> None:
        """Log :meth:`progress_line` (timer callback)."""
        self.get_logger().info(self.progress_line())

    def close(self) -> str:
        """Close the bag (writes ``metadata.yaml``); idempotent; returns the final summary."""
        self._writer.close()
        return f'{self.progress_line()}; bag closed: {self._writer.path}'


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``bag_record`` (ROS arguments are removed before parsing)."""
    p = argparse.ArgumentParser(
        prog='bag_record',
        description='Record star tracker / alignment topics into a rosbag2 bag (exact bytes).',
    )
    p.add_argument('topics', nargs='*', help='topics to record (default: the contract topics)')
    p.add_argument('--all', action='store_true', help='record every topic on the graph')
    p.add_argument('-o', '--output', help='bag directory to create (default: rosbag2_<time>)')
    p.add_argument('-s', '--storage', choices=STORAGES, default='mcap', help='default: mcap')
    p.add_argument(
        '--max-bag-size', type=positive_int, default=None, metavar='BYTES',
        help='start a new storage file when the payload would exceed BYTES',
    )
    p.add_argument(
        '--max-bag-duration', type=positive_float, default=None, metavar='S',
        help='start a new storage file every S seconds of log time',
    )
    p.add_argument(
        '--discovery-period-s', type=positive_float, default=1.0, metavar='S',
        help='period of topic discovery (default 1.0 s)',
    )
    p.add_argument(
        '--progress-period-s', type=positive_float, default=5.0, metavar='S',
        help='period of the progress line (default 5.0 s)',
    )
    return p


def finish_recording(node: BagRecord) -> tuple[bool, str]:
    """``run_node``'s ``finish``: close the bag (``metadata.yaml``), the final line."""
    try:
        return True, node.close()
    except (BagError, OSError) as exc:
        return False, f'bag {node.writer.path} not closed cleanly: {exc}'


def main(args: list[str] | None = None) -> int:
    """Entry point (``_main.run_node``): record until SIGINT/SIGTERM (or a write error: exit 1),
    close the bag with signals ignored, shut down. Exit 2 for a bag that cannot be created."""
    argv = sys.argv if args is None else ['bag_record', *args]
    ns = build_parser().parse_args(remove_ros_args(argv)[1:])
    if ns.all and ns.topics:
        build_parser().error('give topics or --all, not both')
    ns.output = ns.output or default_bag_name()
    return run_node(lambda: BagRecord(ns), 'bag_record', argv,
                    finish=finish_recording,
                    finished=lambda node: 1 if node.failed else None,
                    failures=(Failure(BagError, 2, 'error'),))


if __name__ == '__main__':
    sys.exit(main())
