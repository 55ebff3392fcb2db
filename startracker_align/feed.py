"""The message -> engine glue shared by ``alignment_node`` and ``startracker-align process``.

:class:`EngineFeed` is the one place where a received ``QuaternionStamped`` or ``PointCloud2``
of tracker ``<name>`` becomes a call of :meth:`AlignmentEngine.add_attitude` /
:meth:`AlignmentEngine.add_stars`: the same adapters, the same checks, the same drop reasons.
The live node calls it from its subscription callbacks with the receive time;
:func:`startracker_align.offline.process.process_bag` calls it for every tracker message of a bag,
in log-time order, with the log time (= the recorder's receive time) as receive time. The same
message sequence therefore gives bit-identical estimates live and offline.

A message the adapters refuse is counted with :meth:`AlignmentEngine.reject` under the short
reason :func:`rejection_reason` gives (``wrong_frame_id``, ``bad_stamp``, ``too_many_stars``,
``non_finite_value``, ``non_unit_vector`` / ``non_unit_quaternion``, ``duplicate_star_id``,
``bad_cloud_layout`` / ``bad_attitude``) and reported to the optional ``on_refused`` callback
(the node logs it, throttled); it leaves the estimate unchanged. Clouds of more than
``max_stars_per_frame`` points are refused by the adapter before decoding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from msg_adapters import (
    AdapterError,
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    star_cloud_stamp_ns,
)
from startracker_align.core.engine import AlignmentEngine, PairUpdate

#: ``header.frame_id`` of ``/<name>/attitude`` (contract).
ATTITUDE_FRAME_ID = 'icrf'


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
