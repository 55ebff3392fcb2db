"""``bag_replay``: publish a rosbag2 bag's messages with their original relative timing.

Usage::

    ros2 run startracker_align bag_replay BAG [--rate R] [--loop] [--topics T ...]
        [--remap /from:=/to ...] [--start-offset S] [--wait-for-subscribers N]
        [--wait-timeout-s S] [--progress-period-s S]

Messages go out in log-time order; message ``i`` is published at wall time
``t_start + (log_time_i - log_time_first) / rate`` (``t_start`` = when playing starts, after
``--start-offset`` seconds of the bag are skipped). The stored CDR bytes are published as they
are (``Publisher.publish(bytes)`` -> ``publish_raw``), so header stamps and every other byte are
preserved exactly. Each publisher takes reliability, durability, history and depth from the
first offered QoS profile stored for its topic (RELIABLE, VOLATILE, depth 10 if none).
``--wait-for-subscribers N`` holds playback until every publisher has N matched subscriptions
(at most ``--wait-timeout-s``), so that a late-joining subscriber misses nothing.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
import sys
import threading
import time
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from startracker_align.bags import BagError, BagReader, message_class, open_bag
from startracker_align.nodes._argtypes import non_negative_float, positive_float
from startracker_align.nodes._main import Failure, run_node

_NS_PER_S = 1_000_000_000
#: Longest single sleep while waiting for a message's time: keeps SIGINT responsive.
_MAX_SLEEP_S = 0.05


def parse_remaps(rules: Sequence[str]) -> dict[str, str]:
    """``["/a:=/b", ...]`` -> ``{"/a": "/b"}``.

    Raises:
        ValueError: a rule is not ``/from:=/to`` with two absolute topic names.
    """
    out: dict[str, str] = {}
    for rule in rules:
        src, sep, dst = rule.partition(':=')
        if not sep or not src.startswith('/') or not dst.startswith('/'):
            raise ValueError(f"expected a remap rule '/from:=/to', got {rule!r}")
        out[src] = dst
    return out


def publisher_qos(offered: Sequence[Any]) -> QoSProfile:
    """Publisher QoS from the first offered profile stored in the bag (rosbags ``Qos``)."""
    profile = QoSProfile(depth=10)
    if not offered:
        return profile
    q = offered[0]
    if q.reliability.name in ('RELIABLE', 'BEST_EFFORT'):
        profile.reliability = ReliabilityPolicy[q.reliability.name]
    if q.durability.name in ('VOLATILE', 'TRANSIENT_LOCAL'):
        profile.durability = DurabilityPolicy[q.durability.name]
    if q.history.name == 'KEEP_ALL':
        profile.history = HistoryPolicy.KEEP_ALL
    elif q.depth > 0:
        profile.depth = int(q.depth)
    return profile


@dataclass(frozen=True)
class ReplayPlan:
    """What to play: bag topic -> published topic, and where to start."""

    topics: dict[str, str]
    start_offset_ns: int
    rate: float
    loop: bool


def make_plan(
    bag: BagReader,
    topics: Sequence[str],
    remaps: dict[str, str],
    start_offset_s: float,
    rate: float,
    loop: bool,
) -> ReplayPlan:
    """Check the selection against the bag and build the plan.

    Raises:
        BagError: a selected or remapped topic is not in the bag, or bad rate / offset.
    """
    if not rate > 0:
        raise BagError(f'--rate must be > 0, got {rate}')
    if not start_offset_s >= 0:
        raise BagError(f'--start-offset must be >= 0 s, got {start_offset_s}')
    selected = list(topics) or sorted(bag.topics)
    missing = [t for t in list(selected) + list(remaps) if t not in bag.topics]
    if missing:
        raise BagError(f"topics not in the bag: {', '.join(sorted(set(missing)))}")
    return ReplayPlan(
        {t: remaps.get(t, t) for t in selected},
        int(round(start_offset_s * _NS_PER_S)),
        float(rate),
        bool(loop),
    )


class BagReplay(Node):
    """Publish the messages of one bag; playback runs in a thread, the executor spins."""

    def __init__(self, args: argparse.Namespace, **node_kwargs: Any) -> None:
        super().__init__('bag_replay', **node_kwargs)
        self._bag = open_bag(args.bag)
        try:
            self._plan = make_plan(
                self._bag, args.topics, parse_remaps(args.remap), args.start_offset,
                args.rate, args.loop,
            )
        except ValueError as exc:
            self._bag.close()
            raise BagError(str(exc)) from None
        self._replay_pubs: dict[str, Any] = {}
        for src, dst in self._plan.topics.items():
            cls = message_class(self._bag.topics[src])
            self._replay_pubs[src] = self.create_publisher(
                cls, dst, publisher_qos(self._bag.offered_qos(src))
            )
            self.get_logger().info(f'{src} -> {dst} [{self._bag.topics[src]}]')
        self._wait_subscribers = int(args.wait_for_subscribers)
        self._wait_timeout_s = float(args.wait_timeout_s)
        self._progress_period_s = float(args.progress_period_s)
        self._total = sum(self._bag.message_counts[t] for t in self._plan.topics)
        self._published = 0
        self._stop = threading.Event()
        self.done = Future()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name='bag_replay', daemon=True)
        self._thread.start()

    @property
    def published(self) -> int:
        """Messages published so far (all loops)."""
        return self._published

    @property
    def error(self) -> BaseException | None:
        """The error that ended playback, if any."""
        return self._error

    def stop(self) -> None:
        """Ask the playback thread to stop and wait for it; closes the bag."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        self._bag.close()

    def _run(self) -> None:
        try:
            self._wait_for_subscribers()
            while not self._stop.is_set():
                self._play_once()
                if not self._plan.loop:
                    break
        except BaseException as exc:  # reported by main(); the thread must not die silently
            self._error = exc
        finally:
            if not self.done.done():
                self.done.set_result(self._published)

    def _wait_for_subscribers(self) -> None:
        if self._wait_subscribers <= 0:
            return
        deadline = time.monotonic() + self._wait_timeout_s
        while not self._stop.is_set():
            lacking = [
                src for src, pub in self._replay_pubs.items()
                if pub.get_subscription_count() < self._wait_subscribers
            ]
            if not lacking:
                return
            if time.monotonic() >= deadline:
                self.get_logger().warning(
                    f'starting without {self._wait_subscribers} subscriber(s) on: '
                    + ', '.join(self._plan.topics[t] for t in lacking)
                )
                return
            time.sleep(_MAX_SLEEP_S)

    def _play_once(self) -> None:
        first_ns = self._bag.start_time_ns + self._plan.start_offset_ns
        t0_wall = time.monotonic()
        next_report = t0_wall + self._progress_period_s
        for msg in self._bag.messages(list(self._plan.topics)):
            if msg.log_time_ns < first_ns:
                continue
            due = t0_wall + (msg.log_time_ns - first_ns) / _NS_PER_S / self._plan.rate
            while not self._stop.is_set():
                wait = due - time.monotonic()
                if wait <= 0:
                    break
                time.sleep(min(wait, _MAX_SLEEP_S))
            if self._stop.is_set():
                return
            self._replay_pubs[msg.topic].publish(msg.cdr_bytes)
            self._published += 1
            if time.monotonic() >= next_report:
                self._report(bag_time_s=(msg.log_time_ns - self._bag.start_time_ns) / 1e9)
                next_report += self._progress_period_s

    def _report(self, bag_time_s: float) -> None:
        duration_s = self._bag.duration_ns / 1e9
        self.get_logger().info(
            f'published {self._published} of {self._total} messages, '
            f'bag time {bag_time_s:.1f} / {duration_s:.1f} s'
        )

    def outcome(self) -> int | None:
        """``run_node``'s ``finished``: ``None`` while playing, 0 once playback is over, 2
        when a :class:`BagError` ended it (logged, FATAL).

        Raises:
            BaseException: any other error that ended playback (a bug: traceback).
        """
        if not self.done.done():
            return None
        if isinstance(self._error, BagError):
            self.get_logger().fatal(f'error: {self._error}')
            return 2
        if self._error is not None:
            raise self._error
        return 0

    def summary(self) -> str:
        """Final line: messages published."""
        return f'done: published {self._published} of {self._total} messages'


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``bag_replay`` (ROS arguments are removed before parsing)."""
    p = argparse.ArgumentParser(
        prog='bag_replay', description='Publish a rosbag2 bag with its original timing.'
    )
    p.add_argument('bag', help='bag directory (or .mcap/.db3 file)')
    p.add_argument('--rate', type=positive_float, default=1.0, help='playback speed factor')
    p.add_argument('--loop', action='store_true', help='play again from the start when done')
    p.add_argument('--topics', nargs='+', default=[], metavar='T', help='topics to play')
    p.add_argument(
        '--remap', action='append', default=[], metavar='/FROM:=/TO',
        help='publish bag topic /FROM as /TO (repeatable)',
    )
    p.add_argument(
        '--start-offset', type=non_negative_float, default=0.0, metavar='S',
        help='skip the first S seconds of the bag',
    )
    p.add_argument(
        '--wait-for-subscribers', type=int, default=0, metavar='N',
        help='before playing, wait until every publisher has N subscribers',
    )
    p.add_argument(
        '--wait-timeout-s', type=non_negative_float, default=10.0, metavar='S',
        help='longest wait for subscribers (default 10 s)',
    )
    p.add_argument(
        '--progress-period-s', type=positive_float, default=2.0, metavar='S',
        help='period of the progress line (default 2 s)',
    )
    return p


def split_remap_options(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Take ``--remap /a:=/b`` / ``--remap=/a:=/b`` out of ``argv`` (before ``--ros-args``).

    rcl reads any ``from:=to`` token outside ``--ros-args`` as a (deprecated) global remap rule
    and ``remove_ros_args`` drops it, so our own option must be removed first.

    Returns:
        ``(argv without those options, ["--remap=/a:=/b", ...])``.
    """
    rest: list[str] = []
    remaps: list[str] = []
    it = iter(argv)
    for token in it:
        if token == '--ros-args':
            rest.append(token)
            rest.extend(it)
            break
        if token == '--remap':
            value = next(it, None)
            if value is None:
                rest.append(token)  # argparse reports the missing value
                break
            remaps.append(f'--remap={value}')
        elif token.startswith('--remap='):
            remaps.append(token)
        else:
            rest.append(token)
    return rest, remaps


def finish_playback(node: BagReplay) -> tuple[bool, str]:
    """``run_node``'s ``finish``: stop the playback thread, close the bag; the final line."""
    node.stop()
    return True, node.summary()


def main(args: list[str] | None = None) -> int:
    """Entry point (``_main.run_node``): play until the bag ends or SIGINT/SIGTERM, stop the
    playback thread and close the bag with signals ignored, shut down. Exit 2 for a bag or a
    selection that cannot be played."""
    argv, remaps = split_remap_options(sys.argv if args is None else ['bag_replay', *args])
    ns = build_parser().parse_args(remove_ros_args(argv)[1:] + remaps)
    return run_node(lambda: BagReplay(ns), 'bag_replay', argv,
                    finish=finish_playback,
                    finished=BagReplay.outcome,
                    failures=(Failure(BagError, 2, 'error'),))


if __name__ == '__main__':
    sys.exit(main())
