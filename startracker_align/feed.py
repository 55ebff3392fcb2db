"""The message -> engine glue shared by ``alignment_node`` and ``startracker-align process``.

:class:`EngineFeed` is the one place where a received ``QuaternionStamped`` or ``PointCloud2``
of tracker ``<name>`` becomes a call of :meth:`AlignmentEngine.add_attitude` /
:meth:`AlignmentEngine.add_stars`: the same adapters, the same checks, the same drop reasons.
The live node calls it from its subscription callbacks with the receive time;
:func:`startracker_align.offline.process.process_bag` calls it for every tracker message of a bag,
in log-time order, with the log time (= the recorder's receive time) as receive time. Each call
returns a :class:`FeedOutput`: the pair updates the message completed and the fused attitudes
(:meth:`AlignmentEngine.take_fused_attitudes`, taken here and nowhere else) of the exposures they
completed. The same message sequence therefore gives bit-identical estimates and fused attitudes
live and offline.

A message the adapters refuse is counted with :meth:`AlignmentEngine.reject` under the
:class:`~startracker_align.core.reasons.DropReason` that :func:`rejection_reason` maps the
adapter's :class:`~msg_adapters.AdapterReason` to (one table), and reported to the optional
``on_refused`` callback (the node logs it, throttled); it leaves the estimate unchanged.
Clouds of more than ``max_stars_per_frame`` points are refused by the adapter before decoding.

Serialized messages (their CDR bytes: a raw subscription, a bag) go through
:meth:`EngineFeed.attitude_cdr` / :meth:`EngineFeed.stars_cdr` / :meth:`EngineFeed.many_cdr`:
``msg_adapters.wire`` reads the values straight from the bytes when it proves them valid, and
anything else is deserialized by the caller's function and fed as a message: the outcome of
every message is that of :meth:`EngineFeed.attitude` / :meth:`EngineFeed.stars` on the
deserialized message. Importing this module installs the core's kernel switch as that of the
compiled wire reader (``msg_adapters.wire.set_kernel_lookup`` with ``kernels.get('wire_c')``:
``STARTRACKER_ALIGN_KERNELS=reference`` and ``kernels.reference_only`` control it too).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
import functools
from typing import Any

from msg_adapters import (
    AdapterError,
    AdapterReason,
    StarArrays,
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    star_cloud_stamp_ns,
)
from msg_adapters._common import CONTRACT_UNIT_TOLERANCE
from msg_adapters.batch import NORM_MARGIN, pointcloud2_batch, quaternion_stamped_batch
from msg_adapters.star_cloud import STAR_UNIT_TOLERANCE
from msg_adapters.wire import (
    quaternion_stamped_batch_cdr,
    quaternion_stamped_from_cdr,
    set_kernel_lookup,
    stars_batch_cdr_as,
    stars_from_cdr,
)
from startracker_align.core import kernels
from startracker_align.core.attitude import FusedAttitude
from startracker_align.core.engine import AlignmentEngine, PairUpdate
from startracker_align.core.reasons import DropReason
from startracker_align.core.rotations import UNIT_QUAT_TOLERANCE
from startracker_align.core.types import UNIT_VECTOR_TOLERANCE, FloatArray, StarFrame

#: ``header.frame_id`` of ``/<name>/attitude`` (contract).
ATTITUDE_FRAME_ID = 'icrf'

# the compiled wire reader (msg_adapters._wire_c) follows the core's switch
set_kernel_lookup(functools.partial(kernels.get, 'wire_c'))

# What the adapters prove, so that the engine need not check it again (``prevalidated``):
#: A quaternion the adapters accept (per message: ``| sqrt(q.q) - 1 | <= tolerance``, the very
#: test of ``validate_unit_quat``; batch: the same with NORM_MARGIN to spare; the wire readers
#: ``msg_adapters.wire``: the same with NORM_MARGIN to spare, the norm a sum of four squares
#: whose rounding differs from the dot product's by ~1e-16, far inside the margin) is a finite
#: float64 ``(4,)`` array that passes the engine's unit-quaternion check when the adapters'
#: tolerance is not larger.
_ADAPTERS_PROVE_QUATERNION = CONTRACT_UNIT_TOLERANCE <= UNIT_QUAT_TOLERANCE
#: A cloud the batch adapter accepts (and the wire readers, which prove it with the batch's own
#: functions: ``batch._unit_rows``, the same id rule) has finite vectors with
#: ``| ||v|| - 1 | <= e``,
#: ``e = STAR_UNIT_TOLERANCE - NORM_MARGIN`` (plus 1e-15 for the norm's rounding) and distinct
#: non-zero ids; the engine's test is ``| ||v||^2 - 1 | <= 2 UNIT_VECTOR_TOLERANCE`` (rounding
#: ~1e-15): implied when ``2 e + e^2`` stays below it with that to spare. (The per-message
#: adapter tests ``| ||v|| - 1 | <= 1e-6`` with no margin, which does not imply the engine's
#: test in a band ~5e-13 wide: its clouds are checked by the engine again.)
_STAR_NORM_BOUND = STAR_UNIT_TOLERANCE - NORM_MARGIN + 1e-15
_BATCH_PROVES_STARS = (2 * _STAR_NORM_BOUND + _STAR_NORM_BOUND**2 + 1e-15
                       < 2 * UNIT_VECTOR_TOLERANCE)


#: The drop reason of an adapter refusal, by the adapter's reason and the message kind; a
#: malformed message is ``bad_attitude`` / ``bad_cloud_layout``.
_DROP_REASONS: dict[tuple[AdapterReason, str], DropReason] = {
    **{(r, kind): DropReason(r.value) for kind in ('attitude', 'stars') for r in (
        AdapterReason.WRONG_FRAME_ID, AdapterReason.BAD_STAMP, AdapterReason.NON_FINITE_VALUE,
        AdapterReason.NON_UNIT_VECTOR, AdapterReason.NON_UNIT_QUATERNION,
        AdapterReason.DUPLICATE_STAR_ID)},
    (AdapterReason.TOO_MANY_POINTS, 'stars'): DropReason.TOO_MANY_STARS,
    (AdapterReason.MALFORMED, 'attitude'): DropReason.BAD_ATTITUDE,
    (AdapterReason.MALFORMED, 'stars'): DropReason.BAD_CLOUD_LAYOUT,
}


def rejection_reason(error: AdapterError, kind: str) -> DropReason:
    """The drop reason of a message the adapters refused.

    Args:
        error: what the adapter raised; its :attr:`~AdapterError.reason` says which rule broke.
        kind: ``'attitude'`` or ``'stars'``.
    """
    return _DROP_REASONS.get((error.reason, kind),
                             DropReason.BAD_ATTITUDE if kind == 'attitude'
                             else DropReason.BAD_CLOUD_LAYOUT)


def star_frame(arrays: StarArrays) -> StarFrame:
    """The core's :class:`StarFrame` of the adapter's :class:`~msg_adapters.StarArrays`."""
    return StarFrame(arrays.measured_unit, arrays.catalog_unit, arrays.star_id, arrays.magnitude)


def _frame_of_proven(arrays: StarArrays) -> StarFrame:
    """The frame of a :class:`StarArrays` from the batch or wire readers, not checked again:
    every one they return holds fresh base-class arrays of exactly StarFrame's dtypes and
    shapes, ``m >= 1`` (the compiled wire reader: ``np.empty`` of ``(m, 3)`` float64 twice,
    ``(m,)`` uint32, ``(m,)`` float32, filled in place, ``msg_adapters.wire._allocator``; the
    Python readers: ``star_columns``' ``np.array`` / ``astype`` / ``zeros`` / ``full`` of those
    dtypes, or row slices of them; all decline a cloud of no point): ``StarFrame(...)`` would
    keep them unchanged (:meth:`StarFrame.proven`; test/test_lean_paths.py checks it on every
    reader)."""
    return StarFrame.proven(arrays.measured_unit, arrays.catalog_unit, arrays.star_id,
                            arrays.magnitude)


def _cloud_frames(msgs: Sequence[Any], tracker: str, max_points: int | None
                  ) -> list[tuple[int, StarFrame] | None]:
    """``pointcloud2_batch`` of deserialized clouds, as ``(stamp_ns, StarFrame)``."""
    return [None if v is None else (v[0], _frame_of_proven(v[1]))
            for v in pointcloud2_batch(msgs, expected_frame_id=tracker, max_points=max_points)]


def _cloud_frames_cdr(raws: Sequence[bytes | memoryview], tracker: str, max_points: int | None
                      ) -> list[tuple[int, StarFrame] | None]:
    """``stars_batch_cdr`` of serialized clouds, straight into ``(stamp_ns, StarFrame)``
    (``stars_batch_cdr_as``: the compiled reader's arrays made into the frame at allocation,
    the Python reader's once read; both as :func:`_frame_of_proven` proves)."""
    return stars_batch_cdr_as(StarFrame.proven, raws, expected_frame_id=tracker,
                              max_points=max_points)


#: ``on_refused(tracker, kind, reason, error)``; kind is ``'attitude'`` or ``'stars'``.
RefusedCallback = Callable[[str, str, DropReason, AdapterError], None]


@dataclass(frozen=True)
class FeedOutput:
    """What one tracker message produced, oldest first; both lists possibly empty.

    Attributes:
        updates: the pair updates it completed (``/alignment/<name>/...``, ``--history``).
        attitudes: the fused attitudes of the reference exposures those updates completed
            (``/alignment/attitude`` + ``/alignment/attitude_covariance``, ``--attitude``);
            published after the updates.
    """

    updates: list[PairUpdate] = field(default_factory=list)
    attitudes: list[FusedAttitude] = field(default_factory=list)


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

    def attitude(self, tracker: str, msg: Any, receive_ns: int | None = None) -> FeedOutput:
        """Feed ``/<tracker>/attitude`` (``geometry_msgs/msg/QuaternionStamped``, frame icrf).

        Args:
            tracker: the tracker whose topic delivered ``msg``.
            msg: the message (rclpy, or any object with the same attributes).
            receive_ns: receive time, ns (live: node clock; offline: the bag's log time).

        Returns:
            The pair updates and fused attitudes this message completed (possibly none).
        """
        try:
            stamp_ns, q_xyzw = quaternion_stamped_to_numpy(
                msg, expected_frame_id=ATTITUDE_FRAME_ID
            )
        except AdapterError as exc:
            self._refuse(tracker, 'attitude', exc)
            return self._output([])
        return self._output(self.engine.add_attitude(
            tracker, stamp_ns, q_xyzw, receive_ns, prevalidated=_ADAPTERS_PROVE_QUATERNION))

    def attitude_values(self, tracker: str, stamp_ns: int, q_xyzw: FloatArray,
                        receive_ns: int | None = None) -> FeedOutput:
        """:meth:`attitude` after the adapter: ``(stamp_ns, q_xyzw)`` as
        ``quaternion_stamped_to_numpy`` returned them."""
        return self._output(self.engine.add_attitude(tracker, stamp_ns, q_xyzw, receive_ns))

    def stars(self, tracker: str, msg: Any, receive_ns: int | None = None) -> FeedOutput:
        """Feed ``/<tracker>/stars`` (``sensor_msgs/msg/PointCloud2``, frame ``<tracker>``).

        Args and returns as :meth:`attitude`.
        """
        try:
            arrays = pointcloud2_to_stars(msg, expected_frame_id=tracker,
                                          max_points=self.engine.cfg.max_stars_per_frame)
            stamp_ns = star_cloud_stamp_ns(msg)
        except AdapterError as exc:
            self._refuse(tracker, 'stars', exc)
            return self._output([])
        return self.stars_values(tracker, stamp_ns, arrays, receive_ns)

    def stars_values(self, tracker: str, stamp_ns: int, arrays: StarArrays,
                     receive_ns: int | None = None) -> FeedOutput:
        """:meth:`stars` after the adapter: the stamp and the adapter's star arrays."""
        return self._output(self.engine.add_stars(tracker, stamp_ns, star_frame(arrays),
                                                  receive_ns))

    def attitude_cdr(self, tracker: str, raw: bytes | memoryview, receive_ns: int | None,
                     deserialize: Callable[[bytes | memoryview], Any]) -> FeedOutput:
        """:meth:`attitude` of a serialized message (its CDR bytes), read in one step.

        Args:
            tracker, receive_ns: as :meth:`attitude`.
            raw: the message's CDR bytes.
            deserialize: ``deserialize(raw) -> message``, called only when the wire reader
                (:func:`~msg_adapters.wire.quaternion_stamped_from_cdr`) does not prove the
                bytes valid; the message then goes through :meth:`attitude` (the per-message
                adapter refuses it with its own error, or accepts it). Its exceptions propagate
                unchanged, nothing counted: as when the caller deserializes before feeding.

        Returns:
            As :meth:`attitude`: the same outcome as :meth:`attitude` of the deserialized
            message.
        """
        read = quaternion_stamped_from_cdr(raw, expected_frame_id=ATTITUDE_FRAME_ID)
        if read is None:
            return self.attitude(tracker, deserialize(raw), receive_ns)
        return self._proven_attitude(tracker, read, receive_ns)

    def stars_cdr(self, tracker: str, raw: bytes | memoryview, receive_ns: int | None,
                  deserialize: Callable[[bytes | memoryview], Any]) -> FeedOutput:
        """:meth:`stars` of a serialized message, read in one step
        (:func:`~msg_adapters.wire.stars_from_cdr`); args and returns as
        :meth:`attitude_cdr`."""
        read = stars_from_cdr(raw, expected_frame_id=tracker,
                              max_points=self.engine.cfg.max_stars_per_frame)
        if read is None:
            return self.stars(tracker, deserialize(raw), receive_ns)
        return self._proven_stars(tracker, read, receive_ns)

    def many(self, items: Sequence[tuple[str, str, Any, int | None]]) -> list[FeedOutput]:
        """Feed many messages in order, read by the batch adapters (``msg_adapters.batch``):
        the same outcome per message as :meth:`attitude` / :meth:`stars` one by one.

        Args:
            items: ``(kind, tracker, msg, receive_ns)`` in arrival order, ``kind`` being
                ``'attitude'`` or ``'stars'``.

        Returns:
            The :class:`FeedOutput` of every item, in order.

        The messages of each ``(kind, tracker)`` are read at once; a message the batch proves
        valid goes to the engine with the batch's values (those the per-message adapter would
        return), any other is fed through :meth:`attitude` / :meth:`stars` (the per-message
        adapter refuses it with its own error, or accepts it). The engine sees the messages
        in ``items`` order either way. ``max_stars_per_frame`` is the engine's at the call
        (:attr:`engine` must not be replaced during it).
        """
        return self._many(items, quaternion_stamped_batch, _cloud_frames, None)

    def many_cdr(self, items: Sequence[tuple[str, str, bytes | memoryview, int | None]],
                 deserialize: Callable[[str, bytes | memoryview], Any]) -> list[FeedOutput]:
        """:meth:`many` of serialized messages, read in one step by the wire readers
        (:func:`~msg_adapters.wire.quaternion_stamped_batch_cdr`,
        :func:`~msg_adapters.wire.stars_batch_cdr`): the same outcome per message as
        :meth:`attitude_cdr` / :meth:`stars_cdr` one by one.

        Args:
            items: ``(kind, tracker, raw, receive_ns)`` in arrival order, ``raw`` the CDR bytes.
            deserialize: ``deserialize(kind, raw) -> message`` for the messages the wire
                readers do not prove valid (then fed through :meth:`attitude` / :meth:`stars`);
                called in ``items`` order as they are fed, its exceptions propagate unchanged.
        """
        return self._many(items, quaternion_stamped_batch_cdr, _cloud_frames_cdr, deserialize)

    def many_cdr_into(self, items: Sequence[tuple[str, str, bytes | memoryview, int | None]],
                      deserialize: Callable[[str, bytes | memoryview], Any],
                      updates: list[PairUpdate], attitudes: list[FusedAttitude]) -> None:
        """:meth:`many_cdr` with the outputs appended to ``updates`` and ``attitudes`` (every
        message's pair updates and fused attitudes, in message order: the concatenation of the
        :class:`FeedOutput` s :meth:`many_cdr` would return) instead of one
        :class:`FeedOutput` a message: what ``process`` keeps. Args as :meth:`many_cdr`."""
        self._many(items, quaternion_stamped_batch_cdr, _cloud_frames_cdr, deserialize,
                   (updates, attitudes))

    def _many(self, items: Sequence[tuple[str, str, Any, int | None]],
              read_attitudes: Callable[..., Sequence[Any]],
              read_stars: Callable[..., Sequence[Any]],
              deserialize: Callable[[str, Any], Any] | None,
              into: tuple[list[PairUpdate], list[FusedAttitude]] | None = None
              ) -> list[FeedOutput]:
        """:meth:`many` with the given batch readers (``read_stars`` giving ``(stamp_ns,
        StarFrame)``: :func:`_cloud_frames`, :func:`_cloud_frames_cdr`); a payload they leave
        (``None``) goes through :meth:`attitude` / :meth:`stars`, ``deserialize(kind,
        payload)`` first if given. ``into``: the outputs appended to these two lists (and
        ``[]`` returned) instead of a :class:`FeedOutput` a message."""
        groups: dict[tuple[str, str], list[int]] = {}
        for i, (kind, tracker, _, _) in enumerate(items):
            idx = groups.get((kind, tracker))
            if idx is None:  # a new (kind, tracker): the kind checked once (the first bad item)
                if kind not in ('attitude', 'stars'):
                    raise ValueError(f"item {i}: kind {kind!r}, expected 'attitude' or 'stars'")
                idx = groups[kind, tracker] = []
            idx.append(i)
        values: list[Any] = [None] * len(items)
        max_points = self.engine.cfg.max_stars_per_frame
        for (kind, tracker), idx in groups.items():
            payloads = [items[i][2] for i in idx]
            read = (read_attitudes(payloads, ATTITUDE_FRAME_ID) if kind == 'attitude'
                    else read_stars(payloads, tracker, max_points))
            for i, v in zip(idx, read):
                values[i] = v
        # the engine's calls bound once: the engine is not replaced during a call (many's doc)
        engine = self.engine
        add_attitude, add_stars = engine.add_attitude, engine.add_stars
        take = engine.take_fused_attitudes
        quaternion_proven, stars_proven = _ADAPTERS_PROVE_QUATERNION, _BATCH_PROVES_STARS
        out: list[FeedOutput] = []
        for (kind, tracker, payload, receive_ns), v in zip(items, values):
            if v is not None:
                if kind == 'attitude':
                    done = add_attitude(tracker, v[0], v[1], receive_ns,
                                        prevalidated=quaternion_proven)
                else:
                    done = add_stars(tracker, v[0], v[1], receive_ns, prevalidated=stars_proven)
                fused = take()  # after every message, as _output
            else:
                msg = payload if deserialize is None else deserialize(kind, payload)
                one = (self.attitude if kind == 'attitude' else self.stars)(
                    tracker, msg, receive_ns)
                done, fused = one.updates, one.attitudes
            if into is None:
                out.append(FeedOutput(done, fused))
            else:
                if done:
                    into[0].extend(done)
                if fused:
                    into[1].extend(fused)
        return out

    def _proven_attitude(self, tracker: str, read: tuple[int, FloatArray],
                         receive_ns: int | None) -> FeedOutput:
        """An attitude the batch or wire readers proved valid: ``(stamp_ns, q_xyzw)``."""
        return self._output(self.engine.add_attitude(
            tracker, read[0], read[1], receive_ns, prevalidated=_ADAPTERS_PROVE_QUATERNION))

    def _proven_stars(self, tracker: str, read: tuple[int, StarArrays],
                      receive_ns: int | None) -> FeedOutput:
        """A cloud the batch or wire readers proved valid: ``(stamp_ns, stars)``; its arrays
        go into the frame unchecked (:func:`_frame_of_proven`)."""
        return self._output(self.engine.add_stars(
            tracker, read[0], _frame_of_proven(read[1]), receive_ns,
            prevalidated=_BATCH_PROVES_STARS))

    def _output(self, updates: list[PairUpdate]) -> FeedOutput:
        """The updates and every fused attitude the engine holds: taken after every message
        (a refused one too), so none waits for a later message."""
        return FeedOutput(updates, self.engine.take_fused_attitudes())

    def _refuse(self, tracker: str, kind: str, error: AdapterError) -> None:
        reason = rejection_reason(error, kind)
        self.engine.reject(tracker, reason)
        if self.on_refused is not None:
            self.on_refused(tracker, kind, reason, error)
