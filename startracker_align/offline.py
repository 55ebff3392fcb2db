"""The message -> engine glue shared by ``alignment_node`` and ``startracker-align process``.

:class:`EngineFeed` is the one place where a received ``QuaternionStamped`` or ``PointCloud2``
of tracker ``<name>`` becomes a call of :meth:`AlignmentEngine.add_attitude` /
:meth:`AlignmentEngine.add_stars`: the same adapters, the same checks, the same drop reasons.
The live node calls it from its subscription callbacks with the receive time; :func:`process_bag`
calls it for every tracker message of a bag, in log-time order, with the log time (= the
recorder's receive time) as receive time. The same message sequence therefore gives
bit-identical estimates live and offline.

A message the adapters refuse is counted with :meth:`AlignmentEngine.reject` under the short
reason :func:`rejection_reason` gives (``wrong_frame_id``, ``bad_stamp``, ``too_many_stars``,
``non_finite_value``, ``non_unit_vector`` / ``non_unit_quaternion``, ``duplicate_star_id``,
``bad_cloud_layout`` / ``bad_attitude``) and reported to the optional ``on_refused`` callback
(the node logs it, throttled); it leaves the estimate unchanged. Clouds of more than
``max_stars_per_frame`` points are refused by the adapter before decoding.

The rest of the module is the offline tool's: :func:`process_bag` (bag -> :class:`OfflineResult`),
:func:`result_json`, :func:`write_history_csv`, :func:`plot_convergence`.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from startracker_align.bags import (
    ATTITUDE_MSGTYPE,
    STARS_MSGTYPE,
    BagError,
    decode_tracker_message,
    deserialize,
    discover_trackers,
    open_bag,
)
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, PairUpdate
from startracker_align.msg_adapters import (
    AdapterError,
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    star_cloud_stamp_ns,
)

#: ``header.frame_id`` of ``/<name>/attitude`` (contract).
ATTITUDE_FRAME_ID = 'icrf'

#: Columns of the ``--history`` CSV, one row per estimate update.
HISTORY_COLUMNS: tuple[str, ...] = (
    'stamp_ns', 'tracker', 'theta_x_rad', 'theta_y_rad', 'theta_z_rad',
    'semi_axis_1_arcsec', 'semi_axis_2_arcsec', 'semi_axis_3_arcsec',
)


#: Decoders of :func:`process_bag`: ``builtin`` (default) is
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


class ProcessError(ValueError):
    """Input that cannot be processed (a bag, parameter or data problem); one-line message."""


def rejection_reason(error: AdapterError, kind: str) -> str:
    """Short counter reason for a message refused by the adapters.

    Args:
        error: what the adapter raised (its ``field`` and ``problem``).
        kind: ``'attitude'`` or ``'stars'``.

    Returns:
        ``wrong_frame_id``, ``bad_stamp``, ``too_many_stars``, ``non_finite_value``,
        ``non_unit_vector`` (stars) / ``non_unit_quaternion`` (attitude),
        ``duplicate_star_id``, else ``bad_cloud_layout`` (stars) / ``bad_attitude``.
    """
    fld, problem = error.field, error.problem
    if fld == 'header.frame_id':
        return 'wrong_frame_id'
    if fld.startswith('header'):
        return 'bad_stamp'
    if 'max_points' in problem:
        return 'too_many_stars'
    if 'finite' in problem:
        return 'non_finite_value'
    if 'not a unit' in problem or 'not unit' in problem:
        return 'non_unit_vector' if kind == 'stars' else 'non_unit_quaternion'
    if fld == 'star_id' and 'more than once' in problem:
        return 'duplicate_star_id'
    return 'bad_cloud_layout' if kind == 'stars' else 'bad_attitude'


#: ``on_refused(tracker, kind, reason, error)``; kind is ``'attitude'`` or ``'stars'``.
RefusedCallback = Callable[[str, str, str, AdapterError], None]


class EngineFeed:
    """Turn tracker messages into engine calls (shared by the node and the offline tool).

    Args:
        engine: the engine to feed. The attribute :attr:`engine` may be replaced (the node
            builds a new engine when its parameters change); ``max_stars_per_frame`` is read
            from the current engine's configuration at every message.
        on_refused: called as ``on_refused(tracker, kind, reason, error)`` for every refused
            message, after it was counted; ``None`` = count only.
    """

    def __init__(self, engine: AlignmentEngine, on_refused: RefusedCallback | None = None) -> None:
        self.engine = engine
        self.on_refused = on_refused

    def attitude(self, tracker: str, msg: Any, receive_ns: int | None = None) -> list[PairUpdate]:
        """Feed ``/<tracker>/attitude`` (``geometry_msgs/msg/QuaternionStamped``, frame icrf).

        Args:
            tracker: the tracker whose topic delivered ``msg``.
            msg: the message (rclpy, or any object with the same attributes).
            receive_ns: receive time, ns (live: node clock; offline: the bag's log time).

        Returns:
            The pair updates this message completed (possibly none).
        """
        try:
            stamp_ns, q_xyzw = quaternion_stamped_to_numpy(
                msg, expected_frame_id=ATTITUDE_FRAME_ID
            )
        except AdapterError as exc:
            self._refuse(tracker, 'attitude', exc)
            return []
        return self.engine.add_attitude(tracker, stamp_ns, q_xyzw, receive_ns)

    def stars(self, tracker: str, msg: Any, receive_ns: int | None = None) -> list[PairUpdate]:
        """Feed ``/<tracker>/stars`` (``sensor_msgs/msg/PointCloud2``, frame ``<tracker>``).

        Args and returns as :meth:`attitude`.
        """
        try:
            stars = pointcloud2_to_stars(msg, expected_frame_id=tracker,
                                         max_points=self.engine.cfg.max_stars_per_frame)
            stamp_ns = star_cloud_stamp_ns(msg)
        except AdapterError as exc:
            self._refuse(tracker, 'stars', exc)
            return []
        return self.engine.add_stars(tracker, stamp_ns, stars, receive_ns)

    def _refuse(self, tracker: str, kind: str, error: AdapterError) -> None:
        reason = rejection_reason(error, kind)
        self.engine.reject(tracker, reason)
        if self.on_refused is not None:
            self.on_refused(tracker, kind, reason, error)


# --------------------------------------------------------------------------------------------
# offline processing of a bag
# --------------------------------------------------------------------------------------------


@dataclass
class OfflineResult:
    """What :func:`process_bag` found.

    Attributes:
        config: the alignment configuration used.
        final: last update of every aligned tracker that got one, ``{name: PairUpdate}``.
        history: every update, in order.
        pairs_used: total star pairs used per aligned tracker over all exposures.
        counters: drop counters by tracker and reason (engine's and :class:`EngineFeed`'s).
        messages: tracker messages fed.
        bag: the bag's path.
    """

    config: AlignmentConfig
    final: dict[str, PairUpdate] = field(default_factory=dict)
    history: list[PairUpdate] = field(default_factory=list)
    pairs_used: dict[str, int] = field(default_factory=dict)
    counters: dict[str, dict[str, int]] = field(default_factory=dict)
    messages: int = 0
    bag: str = ''


def _check_tracker_topics(topics: dict[str, str], cfg: AlignmentConfig) -> None:
    """Raise :class:`ProcessError` naming the first problem with the bag's tracker topics."""
    expected = {'attitude': ATTITUDE_MSGTYPE, 'stars': STARS_MSGTYPE}
    for name in cfg.all_trackers:
        for kind, msgtype in expected.items():
            topic = f'/{name}/{kind}'
            if topic in topics and topics[topic] != msgtype:
                raise ProcessError(f'topic {topic} has type {topics[topic]}, expected {msgtype}')
    found = discover_trackers(topics)
    if not found:
        raise ProcessError(
            'bag has no star tracker topics (/<name>/attitude QuaternionStamped + '
            '/<name>/stars PointCloud2)'
        )
    if len(found) == 1:
        (only,) = found
        raise ProcessError(
            f'bag has only one star tracker ({only}); alignment needs the reference '
            f'{cfg.reference_tracker} and at least one of {", ".join(cfg.trackers)}'
        )
    try:
        discover_trackers(topics, required=cfg.all_trackers)
    except BagError as exc:
        raise ProcessError(f'{exc} (bag trackers: {", ".join(found)})') from None


def process_bag(
    bag_path: str | os.PathLike[str],
    cfg: AlignmentConfig,
    decoder: str = 'builtin',
    progress: Callable[[int, int], None] | None = None,
) -> OfflineResult:
    """Run the alignment over a bag, message by message, exactly as the live node would.

    Args:
        bag_path: rosbag2 bag (mcap or sqlite3).
        cfg: alignment configuration (reference, aligned trackers, ...).
        decoder: one of :data:`DECODERS` (``"builtin"``, ``"rclpy"``, ``"rosbags"``).
        progress: called as ``progress(done, total)`` (tracker messages) now and then.

    Raises:
        BagError: the bag cannot be read (missing, not a bag, truncated, corrupt, empty, ...)
            or a message does not decode; unknown decoder.
        ProcessError: wrong topic types, missing topics, one tracker only, no usable exposure.
    """
    decode = message_decoder(decoder)
    result = OfflineResult(config=cfg, bag=str(bag_path))
    with open_bag(bag_path) as bag:
        _check_tracker_topics(bag.topics, cfg)
        engine = AlignmentEngine(cfg)
        feed = EngineFeed(engine)
        route: dict[str, tuple[Callable[..., list[PairUpdate]], str]] = {}
        for name in cfg.all_trackers:
            route[f'/{name}/attitude'] = (feed.attitude, name)
            route[f'/{name}/stars'] = (feed.stars, name)
        total = sum(bag.message_counts.get(t, 0) for t in route)
        for i, m in enumerate(bag.messages([t for t in route if t in bag.topics])):
            handler, name = route[m.topic]
            msg = decode(m.msgtype, m.cdr_bytes)
            for update in handler(name, msg, m.log_time_ns):
                result.history.append(update)
                result.final[update.tracker] = update
            result.messages = i + 1
            if progress is not None and i % 256 == 0:
                progress(i + 1, total)
        if progress is not None:
            progress(result.messages, total)
    result.counters = {t: dict(c) for t, c in engine.counters.items() if c}
    result.pairs_used = {n: int(p.total_pairs_used) for n, p in engine.pairs.items()}
    missing = [n for n in cfg.trackers if n not in result.final]
    if missing:
        why = '; '.join(
            f'{t}: ' + ', '.join(f'{k} {v}' for k, v in sorted(c.items()))
            for t, c in sorted(result.counters.items())
        ) or 'no exposure pairs matched'
        raise ProcessError(
            f'no estimate for {", ".join(missing)}: no usable exposure in the bag ({why})'
        )
    return result


def _floats(a: Any) -> Any:
    return np.asarray(a, dtype=np.float64).tolist()


def result_json(result: OfflineResult) -> dict[str, Any]:
    """The contract's offline result (``docs/interfaces.md``), plus provenance and counters.

    ``{"trackers": {<name>: {"reference", "frames", "pairs_used", "relative_attitude_xyzw",
    "misalignment_xyzw", "misalignment_rotvec_rad", "ellipsoid_rad2", "stamp_ns",
    "semi_axes_arcsec"}}, "bag", "estimator", "drop_counters"}``; ``pairs_used`` is the total
    over all exposures, ``stamp_ns`` that of the last exposure used.
    """
    trackers = {}
    for name in result.config.trackers:
        u = result.final[name]
        trackers[name] = {
            'reference': u.reference,
            'frames': int(u.frames),
            'pairs_used': int(result.pairs_used.get(name, 0)),
            'relative_attitude_xyzw': _floats(u.relative_attitude_xyzw),
            'misalignment_xyzw': _floats(u.misalignment_xyzw),
            'misalignment_rotvec_rad': _floats(u.misalignment_rotvec_rad),
            'ellipsoid_rad2': _floats(u.ellipsoid_rad2),
            'stamp_ns': int(u.stamp_ns),
            'semi_axes_arcsec': _floats(u.semi_axes_arcsec),
        }
    return {
        'trackers': trackers,
        'bag': result.bag,
        'estimator': result.config.estimator,
        'drop_counters': result.counters,
    }


def history_rows(history: Iterable[PairUpdate]) -> list[list[Any]]:
    """Rows of :data:`HISTORY_COLUMNS`, one per update."""
    rows = []
    for u in history:
        theta = np.asarray(u.misalignment_rotvec_rad, dtype=np.float64)
        axes = np.asarray(u.semi_axes_arcsec, dtype=np.float64)
        rows.append([int(u.stamp_ns), u.tracker, *map(repr, theta.tolist()),
                     *map(repr, axes.tolist())])
    return rows


def write_history_csv(history: Iterable[PairUpdate], stream: io.TextIOBase) -> None:
    """Write the per-exposure history as CSV (header :data:`HISTORY_COLUMNS`)."""
    writer = csv.writer(stream, lineterminator='\n')
    writer.writerow(HISTORY_COLUMNS)
    writer.writerows(history_rows(history))


def plot_convergence(result: OfflineResult, path: str | os.PathLike[str]) -> None:
    """Convergence figure (PNG via matplotlib's Agg backend), one column per aligned tracker:
    the three components of θ̂ (top) and the three semi-axes of P on a log scale (bottom), in
    arcsec against time since the first exposure."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from startracker_align.core.rotations import ARCSEC_PER_RAD

    names = list(result.config.trackers)
    fig, axes = plt.subplots(2, len(names), figsize=(6.0 * len(names), 6.5), squeeze=False,
                             sharex='col')
    t0 = min(u.stamp_ns for u in result.history)
    for col, name in enumerate(names):
        ups = [u for u in result.history if u.tracker == name]
        t_s = np.array([(u.stamp_ns - t0) / 1e9 for u in ups])
        theta = np.array([u.misalignment_rotvec_rad for u in ups]) * ARCSEC_PER_RAD
        semi = np.array([u.semi_axes_arcsec for u in ups])
        ax = axes[0][col]
        for i, label in enumerate(('x', 'y', 'z')):
            ax.plot(t_s, theta[:, i], label=f'θ̂_{label}')
        ax.set_ylabel('θ̂ (arcsec)')
        ax.set_title(f'{name} relative to {ups[0].reference}')
        ax.legend(loc='best')
        ax.grid(True, alpha=0.3)
        ax = axes[1][col]
        for i in range(3):
            ax.semilogy(t_s, semi[:, i], label=f'semi-axis {i + 1}')
        ax.set_ylabel('ellipsoid semi-axes (arcsec)')
        ax.set_xlabel('time since first exposure (s)')
        ax.legend(loc='best')
        ax.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.fspath(path), format='png', dpi=100)
    plt.close(fig)


def tmp_path_for(path: Path) -> Path:
    """A temporary sibling of ``path`` (same directory, so a rename is atomic)."""
    return path.with_name(f'.{path.name}.{os.getpid()}.tmp')


# --------------------------------------------------------------------------------------------
# simulated scenario -> bag (no DDS)
# --------------------------------------------------------------------------------------------


def write_scenario_bag(
    scenario: Any,
    duration_s: float,
    out: str | os.PathLike[str],
    storage: str = 'mcap',
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Write the messages the ``star_tracker_sim`` nodes would publish for ``scenario``.

    For each exposure index ``k`` (from each tracker's ``start_index``; exposures whose stamp
    lies within ``duration_s`` of the first) and each tracker in scenario order, the
    ``/<name>/attitude`` and then the ``/<name>/stars`` message, built by the msg_adapters from
    ``TrackerSimulator(scenario, name).exposure(k)`` and serialized by rclpy; log time = stamp.
    Publisher QoS recorded: RELIABLE, VOLATILE, KEEP_LAST 10.

    Args:
        scenario: a :class:`startracker_align.core.simulator.Scenario`.
        duration_s: simulated time span, s (> 0); at least one exposure is written.
        out: bag directory to create (must not exist).
        storage: ``"mcap"`` or ``"sqlite3"``.
        progress: called with the number of exposure indices done, after each.

    Returns:
        ``{topic: message count}``.

    Raises:
        ValueError: non-positive duration. BagError: the bag cannot be written.
    """
    from rclpy.qos import QoSProfile

    from startracker_align.bags import BagWriter, serialize
    from startracker_align.core.simulator import TrackerSimulator
    from startracker_align.msg_adapters import (
        numpy_to_quaternion_stamped,
        stars_to_pointcloud2,
    )

    if not duration_s > 0:
        raise ValueError(f'duration_s must be > 0, got {duration_s!r}')
    sims = [TrackerSimulator(scenario, name) for name in scenario.tracker_names]
    period_ns = int(scenario.period_ns)
    k_first = min(int(s.spec.start_index) for s in sims)
    n = max(1, -(-int(round(duration_s * 1e9)) // period_ns))  # ceil(duration / period)
    qos = [QoSProfile(depth=10)]
    with BagWriter(out, storage) as writer:  # type: ignore[arg-type]
        for sim in sims:
            writer.add_topic(f'/{sim.name}/attitude', ATTITUDE_MSGTYPE, qos)
            writer.add_topic(f'/{sim.name}/stars', STARS_MSGTYPE, qos)
        for i, k in enumerate(range(k_first, k_first + n)):
            for sim in sims:
                if k < sim.spec.start_index:
                    continue
                exp = sim.exposure(k)
                att = numpy_to_quaternion_stamped(exp.stamp_ns, exp.attitude_xyzw,
                                                  ATTITUDE_FRAME_ID)
                cloud = stars_to_pointcloud2(exp.stamp_ns, sim.name, exp.stars)
                writer.write(f'/{sim.name}/attitude', serialize(att), exp.stamp_ns)
                writer.write(f'/{sim.name}/stars', serialize(cloud), exp.stamp_ns)
            if progress is not None:
                progress(i + 1)
        return writer.topic_message_counts
