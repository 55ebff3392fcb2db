"""``startracker-align process``: a bag run through the alignment exactly as the live node would.

:func:`process_bag` (bag -> :class:`OfflineResult`) feeds every tracker message through
:class:`startracker_align.feed.EngineFeed`, the node's own glue; :func:`result_json`,
:func:`write_history_csv`, :func:`write_attitude_csv` and :func:`plot_convergence` write the
contract's offline outputs; :func:`write_outputs` writes them all atomically (the single-bag
``process`` command and every bag of ``process --output-dir`` go through it, so their files are
the same byte for byte).
"""

from __future__ import annotations

import contextlib
import csv
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
import io
import itertools
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from startracker_align.bags import (
    ATTITUDE_MSGTYPE,
    STARS_MSGTYPE,
    BagError,
    discover_trackers,
    message_decoder,
    open_bag,
)
from startracker_align.core.atomic import atomic_path
from startracker_align.core.attitude import FusedAttitude
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, PairUpdate, fill_semi_axes
from startracker_align.feed import EngineFeed

#: Tracker messages read, decoded and adapted at a time by :func:`process_bag` (bounds the
#: memory of a batch; large enough that the per-call numpy overhead is spread thin).
BATCH_MESSAGES = 512

#: Columns of the ``--history`` CSV, one row per estimate update.
HISTORY_COLUMNS: tuple[str, ...] = (
    'stamp_ns', 'tracker', 'theta_x_rad', 'theta_y_rad', 'theta_z_rad',
    'p_xx_rad2', 'p_xy_rad2', 'p_xz_rad2', 'p_yy_rad2', 'p_yz_rad2', 'p_zz_rad2',
    'semi_axis_1_arcsec', 'semi_axis_2_arcsec', 'semi_axis_3_arcsec',
)
"""Contract v2: ``stamp_ns, tracker``, θ̂ (rad, ``<ref>``), the upper triangle of P (rad², row
by row); then, ours ("more may follow"), the semi-axes of P ascending (arcsec)."""
#: Upper-triangle indices of a 3 x 3 matrix, row by row (xx, xy, xz, yy, yz, zz).
UPPER_TRIANGLE = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

#: Columns of the ``--attitude`` CSV (contract), one row per fused exposure: the orientation of
#: ``<ref>`` in ``icrf`` (x, y, z, w), then the upper triangle of its covariance C, rad².
ATTITUDE_COLUMNS: tuple[str, ...] = (
    'stamp_ns', 'q_x', 'q_y', 'q_z', 'q_w',
    'c_xx_rad2', 'c_xy_rad2', 'c_xz_rad2', 'c_yy_rad2', 'c_yz_rad2', 'c_zz_rad2',
)
#: Row-major indices of the upper triangle of a (3, 3) matrix, in ATTITUDE_COLUMNS' order.
_UPPER_3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class ProcessError(ValueError):
    """Input that cannot be processed (a bag, parameter or data problem); one-line message."""


@dataclass
class OfflineResult:
    """What :func:`process_bag` found.

    Attributes:
        config: the alignment configuration used.
        final: last update of every aligned tracker that got one, ``{name: PairUpdate}``.
        history: every update, in order.
        attitudes: every fused attitude (one per fused reference exposure), in order.
        pairs_used: total star pairs used per aligned tracker over all exposures.
        counters: drop counters by tracker and reason (engine's and :class:`EngineFeed`'s).
        messages: tracker messages fed.
        bag: the bag's path.
    """

    config: AlignmentConfig
    final: dict[str, PairUpdate] = field(default_factory=dict)
    history: list[PairUpdate] = field(default_factory=list)
    attitudes: list[FusedAttitude] = field(default_factory=list)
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
        decoder: one of :data:`DECODERS` (``"builtin"``, ``"rclpy"``, ``"rosbags"``). With
            ``"builtin"`` the messages are read straight from their CDR bytes by
            ``msg_adapters.wire`` (:meth:`EngineFeed.many_cdr_into`) and only those it leaves are
            decoded (:func:`~startracker_align.bags.decode_tracker_message`); the others decode
            every message, then the batch adapters (:meth:`EngineFeed.many`). The same
            outcome either way.
        progress: called as ``progress(done, total)`` (tracker messages) now and then.

    Raises:
        BagError: the bag cannot be read (missing, not a bag, truncated, corrupt, empty, ...)
            or a message does not decode; unknown decoder.
        ProcessError: wrong topic types, missing topics, one tracker only, no usable exposure.
    """
    decode = message_decoder(decoder)
    msgtypes = {'attitude': ATTITUDE_MSGTYPE, 'stars': STARS_MSGTYPE}

    def fallback(kind: str, raw: bytes | memoryview) -> Any:
        return decode(msgtypes[kind], raw)

    result = OfflineResult(config=cfg, bag=str(bag_path))
    with open_bag(bag_path) as bag:
        _check_tracker_topics(bag.topics, cfg)
        engine = AlignmentEngine(cfg)
        feed = EngineFeed(engine)
        route: dict[str, tuple[str, str]] = {}
        for name in cfg.all_trackers:
            route[f'/{name}/attitude'] = ('attitude', name)
            route[f'/{name}/stars'] = ('stars', name)
        total = sum(bag.message_counts.get(t, 0) for t in route)
        wanted = [t for t in route if t in bag.topics]
        # BATCH_MESSAGES at a time through the batch readers (the same outcome per message as
        # one by one, fewer numpy calls); the engine sees them in order. The built-in decoder:
        # the wire readers straight from the CDR bytes (EngineFeed.many_cdr_into: the outputs
        # straight into the result's lists; the bag read as plain tuples, raw_messages), the
        # built-in decoder for what they leave; the others: decoded (with each message's own
        # type, BagMessage.msgtype), then the batch adapters (many).
        if decoder == 'builtin':
            raws = bag.raw_messages(wanted)
            while chunk := list(itertools.islice(raws, BATCH_MESSAGES)):
                feed.many_cdr_into([(*route[topic], raw, log_ns) for topic, raw, log_ns in chunk],
                                   fallback, result.history, result.attitudes)
                result.messages += len(chunk)
                if progress is not None:
                    progress(result.messages, total)
        else:
            messages = bag.messages(wanted)
            while batch := list(itertools.islice(messages, BATCH_MESSAGES)):
                for out in feed.many([(*route[m.topic], decode(m.msgtype, m.cdr_bytes),
                                       m.log_time_ns) for m in batch]):
                    result.history.extend(out.updates)
                    result.attitudes.extend(out.attitudes)
                result.messages += len(batch)
                if progress is not None:
                    progress(result.messages, total)
        if progress is not None:
            progress(result.messages, total)
        for update in result.history:  # the last update of every tracker
            result.final[update.tracker] = update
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
    "misalignment_xyzw", "misalignment_rotvec_rad", "ellipsoid_rad2",
    "feasible_set_vertices_rad" ((N, 3), rad; empty for a point estimator), "stamp_ns",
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
            'feasible_set_vertices_rad': _floats(u.feasible_set_vertices_rad),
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
    history = list(history)
    fill_semi_axes(history)  # one eigenvalue call for all of them
    rows = []
    for u in history:
        theta = np.asarray(u.misalignment_rotvec_rad, dtype=np.float64)
        p = np.asarray(u.ellipsoid_rad2, dtype=np.float64)
        axes = np.asarray(u.semi_axes_arcsec, dtype=np.float64)
        rows.append([int(u.stamp_ns), u.tracker, *map(repr, theta.tolist()),
                     *(repr(float(p[i, j])) for i, j in UPPER_TRIANGLE),
                     *map(repr, axes.tolist())])
    return rows


def write_history_csv(history: Iterable[PairUpdate], stream: io.TextIOBase) -> None:
    """Write the per-exposure history as CSV (header :data:`HISTORY_COLUMNS`)."""
    writer = csv.writer(stream, lineterminator='\n')
    writer.writerow(HISTORY_COLUMNS)
    writer.writerows(history_rows(history))


def attitude_rows(attitudes: Iterable[FusedAttitude]) -> list[list[Any]]:
    """Rows of :data:`ATTITUDE_COLUMNS`, one per fused attitude; floats by ``repr``
    (bit-exact when read back with ``float``)."""
    rows = []
    for a in attitudes:
        q = np.asarray(a.q_ref_in_icrf_xyzw, dtype=np.float64)
        c = np.asarray(a.covariance_rad2, dtype=np.float64)
        rows.append([int(a.stamp_ns), *map(repr, q.tolist()),
                     *(repr(float(c[i, j])) for i, j in _UPPER_3)])
    return rows


def write_attitude_csv(attitudes: Iterable[FusedAttitude], stream: io.TextIOBase) -> None:
    """Write the fused attitudes as CSV (header :data:`ATTITUDE_COLUMNS`)."""
    writer = csv.writer(stream, lineterminator='\n')
    writer.writerow(ATTITUDE_COLUMNS)
    writer.writerows(attitude_rows(attitudes))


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
    fill_semi_axes(result.history)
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


def write_outputs(
    result: OfflineResult,
    output: str | os.PathLike[str],
    history: str | os.PathLike[str] | None = None,
    attitude: str | os.PathLike[str] | None = None,
    plot: str | os.PathLike[str] | None = None,
) -> None:
    """Write the JSON result and the optional CSV histories and figure, all or none.

    Each file is written to a temporary sibling; all are renamed into place only once every one
    is complete (the ExitStack leaves the :func:`atomic_path` contexts in order), so a failure
    leaves nothing new at any of the paths.

    Args:
        result: what :func:`process_bag` found.
        output: the JSON result (:func:`result_json`).
        history: the per-update CSV (:func:`write_history_csv`), or None.
        attitude: the fused-attitude CSV (:func:`write_attitude_csv`), or None.
        plot: the convergence PNG (:func:`plot_convergence`), or None.

    Raises:
        OSError: a file cannot be written or renamed.
    """
    paths = [Path(output)] + [Path(p) for p in (history, attitude, plot) if p is not None]
    with contextlib.ExitStack() as stack:
        temps = {path: stack.enter_context(atomic_path(path)) for path in paths}
        with open(temps[Path(output)], 'w', encoding='utf-8') as f:
            json.dump(result_json(result), f, indent=2, allow_nan=False)
            f.write('\n')
        if history is not None:
            with open(temps[Path(history)], 'w', encoding='utf-8', newline='') as f:
                write_history_csv(result.history, f)
        if attitude is not None:
            with open(temps[Path(attitude)], 'w', encoding='utf-8', newline='') as f:
                write_attitude_csv(result.attitudes, f)
        if plot is not None:
            plot_convergence(result, temps[Path(plot)])
