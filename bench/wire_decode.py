"""Decode + adapt of the tracker messages, old two-step path against the one-step wire readers
(issue 11): a script, not a test; it prints a table and asserts nothing.

    .venv/bin/python bench/wire_decode.py [--bag DIR] [--exposures N] [--repeats K] [--no-pin]

On the same messages of one paper-scenario bag (``--bag``, else a bag of ``--exposures``
exposures simulated into a temporary directory), in one run, pinned to the least busy core
(``startracker_align.benchmarks.throughput.one_core``), the minimum of ``--repeats`` runs, timed
by the CPU time of the process (:data:`CLOCK`):

* offline, old: ``decode_tracker_message`` of every message, then the batch adapters
  (``quaternion_stamped_batch`` / ``pointcloud2_batch``) per topic over chunks of
  ``BATCH_MESSAGES``, as ``process_bag`` did (``EngineFeed.many``);
* offline, new: the wire batch readers (``quaternion_stamped_batch_cdr`` / ``stars_batch_cdr``)
  on the CDR bytes, the same chunks, as ``EngineFeed.many_cdr``: with the compiled reader
  (kernel ``wire_c``, ``msg_adapters._wire_c``) and without it (``kernels.reference_only``: the
  Python readers);
* per message (the live node's shape): rclpy ``deserialize_message`` + the per-message adapters
  (the node today is this plus rclpy's take), ``decode_tracker_message`` + the per-message
  adapters, and the single wire readers (``quaternion_stamped_from_cdr`` / ``stars_from_cdr``),
  compiled and Python;
* ``process_bag`` end to end (exposures/s), old path (``many_cdr`` replaced for the run by the
  old decode-then-``many``), new, and new with the Python wire readers, alternated,
  ``--process-repeats`` runs each (best and median: the machine may be shared).

Every path is checked to give values for every message (the bag is valid), and the two
``process_bag`` runs the same final estimate.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
import sys
import tempfile
import time
from typing import Any

from geometry_msgs.msg import QuaternionStamped
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2

from msg_adapters import pointcloud2_to_stars, quaternion_stamped_to_numpy, star_cloud_stamp_ns
from msg_adapters.batch import pointcloud2_batch, quaternion_stamped_batch
from msg_adapters.wire import (
    quaternion_stamped_batch_cdr,
    quaternion_stamped_from_cdr,
    stars_batch_cdr,
    stars_from_cdr,
)
from startracker_align.bags import decode_tracker_message, open_bag
from startracker_align.benchmarks.throughput import one_core, paper_config
from startracker_align.core import kernels
from startracker_align.core.simulator import load_scenario
from startracker_align.feed import ATTITUDE_FRAME_ID, EngineFeed
from startracker_align.offline.process import BATCH_MESSAGES, process_bag
from startracker_align.offline.simulate import write_scenario_bag


#: The clock: this process's CPU time, not wall time. The machine is shared (2 cores, several
#: jobs): wall time swings by +-30 % from run to run with the other jobs, the CPU time of a
#: single-threaded pinned process much less (what is left: cache and frequency effects).
CLOCK = time.process_time


def _best(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    best, out = float('inf'), None
    for _ in range(repeats):
        t0 = CLOCK()
        out = fn()
        best = min(best, CLOCK() - t0)
    return best, out


def _chunks(msgs: list[Any]) -> Iterator[dict[str, list[Any]]]:
    """``BATCH_MESSAGES`` at a time, the messages of each topic together."""
    for start in range(0, len(msgs), BATCH_MESSAGES):
        groups: dict[str, list[Any]] = {}
        for m in msgs[start:start + BATCH_MESSAGES]:
            groups.setdefault(m.topic, []).append(m)
        yield groups


def old_offline(msgs: list[Any], max_points: int) -> list[Any]:
    out: list[Any] = []
    for groups in _chunks(msgs):
        for topic, group in groups.items():
            decoded = [decode_tracker_message(m.msgtype, m.cdr_bytes) for m in group]
            if topic.endswith('/attitude'):
                out += quaternion_stamped_batch(decoded, ATTITUDE_FRAME_ID)
            else:
                out += pointcloud2_batch(decoded, topic.split('/')[1], max_points)
    return out


def new_offline(msgs: list[Any], max_points: int) -> list[Any]:
    out: list[Any] = []
    for groups in _chunks(msgs):
        for topic, group in groups.items():
            raws = [m.cdr_bytes for m in group]
            if topic.endswith('/attitude'):
                out += quaternion_stamped_batch_cdr(raws, ATTITUDE_FRAME_ID)
            else:
                out += stars_batch_cdr(raws, topic.split('/')[1], max_points)
    return out


def per_message(decode: Callable[[Any], tuple[Any, Any]] | None, msgs: list[Any],
                max_points: int) -> list[Any]:
    """The per-message adapters on ``decode(m) -> (attitude msg | None, cloud msg | None)``,
    or (``decode`` None) the single wire readers."""
    out: list[Any] = []
    for m in msgs:
        tracker = m.topic.split('/')[1]
        is_attitude = m.topic.endswith('/attitude')
        if decode is None:
            out.append(quaternion_stamped_from_cdr(m.cdr_bytes, ATTITUDE_FRAME_ID) if is_attitude
                       else stars_from_cdr(m.cdr_bytes, tracker, max_points))
            continue
        msg = decode(m)
        if is_attitude:
            out.append(quaternion_stamped_to_numpy(msg, ATTITUDE_FRAME_ID))
        else:
            out.append((star_cloud_stamp_ns(msg),
                        pointcloud2_to_stars(msg, tracker, max_points)))
    return out


def _rclpy(m: Any) -> Any:
    return deserialize_message(m.cdr_bytes, QuaternionStamped if m.topic.endswith('/attitude')
                               else PointCloud2)


def _builtin(m: Any) -> Any:
    return decode_tracker_message(m.msgtype, m.cdr_bytes)


def python_wire(fn: Callable[[], Any]) -> Callable[[], Any]:
    """``fn`` with the Python wire readers only (the compiled reader switched off)."""
    def run() -> Any:
        with kernels.reference_only('wire_c'):
            return fn()
    return run


@contextlib.contextmanager
def old_process_path() -> Iterator[None]:
    """``process_bag`` as before the wire readers: every message decoded, then ``many``."""
    new = EngineFeed.many_cdr

    def many_cdr(self: EngineFeed, items: Any, deserialize: Any) -> Any:
        return self.many([(k, t, deserialize(k, r), rt) for k, t, r, rt in items])

    EngineFeed.many_cdr = many_cdr  # type: ignore[method-assign]
    try:
        yield
    finally:
        EngineFeed.many_cdr = new  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--bag', type=Path, help='a paper-scenario bag (default: simulate one)')
    parser.add_argument('--exposures', type=int, default=3000)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--process-repeats', type=int, default=7,
                        help='process_bag runs of each path, alternated (default 7)')
    parser.add_argument('--no-pin', action='store_true')
    args = parser.parse_args(argv)
    cfg = paper_config()
    with contextlib.ExitStack() as stack:
        bag = args.bag
        if bag is None:
            bag = Path(stack.enter_context(tempfile.TemporaryDirectory())) / 'paper'
            scenario = load_scenario('paper')
            write_scenario_bag(scenario, args.exposures * scenario.period_ns / 1e9, bag, 'mcap')
        pinning = stack.enter_context(one_core(not args.no_pin))
        topics = [f'/{n}/{k}' for n in cfg.all_trackers for k in ('attitude', 'stars')]
        with open_bag(bag) as reader:
            msgs = list(reader.messages(topics))
        exposures = sum(m.topic == f'/{cfg.reference_tracker}/attitude' for m in msgs)
        max_points = cfg.max_stars_per_frame
        rows: list[tuple[str, float]] = []
        cases: list[tuple[str, Callable[[], list[Any]]]] = [
            ('offline old: decode_tracker_message + batch adapters',
             lambda: old_offline(msgs, max_points)),
            ('offline new: wire batch readers, compiled (wire_c)',
             lambda: new_offline(msgs, max_points)),
            ('offline new: wire batch readers, Python',
             python_wire(lambda: new_offline(msgs, max_points))),
            ('per message: rclpy deserialize_message + adapters',
             lambda: per_message(_rclpy, msgs, max_points)),
            ('per message: decode_tracker_message + adapters',
             lambda: per_message(_builtin, msgs, max_points)),
            ('per message: wire single readers, compiled (wire_c)',
             lambda: per_message(None, msgs, max_points)),
            ('per message: wire single readers, Python',
             python_wire(lambda: per_message(None, msgs, max_points))),
        ]
        for name, fn in cases:
            dt, out = _best(fn, args.repeats)
            missing = sum(v is None for v in out)
            if missing:
                print(f'{name}: {missing} messages not read', file=sys.stderr)
                return 1
            rows.append((name, dt / exposures * 1e6))
        labels = ('old', 'new', 'new, Python wire readers')
        runs: dict[str, list[float]] = {label: [] for label in labels}
        finals: dict[str, Any] = {}
        for k in range(args.process_repeats):
            for label in labels[k % 3:] + labels[:k % 3]:
                with (old_process_path() if label == 'old' else
                      kernels.reference_only('wire_c') if label != 'new' else
                      contextlib.nullcontext()):
                    t0 = CLOCK()
                    result = process_bag(bag, cfg)
                    runs[label].append(CLOCK() - t0)
                u = result.final['st2']
                finals[label] = (u.frames, u.misalignment_xyzw.tobytes(),
                                 u.ellipsoid_rad2.tobytes())
        same = finals['old'] == finals['new'] == finals['new, Python wire readers']
    print(f'{len(msgs)} messages, {exposures} exposures (2 trackers: 4 messages each); '
          f'{pinning}; CPU time of this process, min of {args.repeats}; '
          f"wire_c {kernels.status()['wire_c']}")
    print()
    print('| decode + adapt | µs / exposure |')
    print('| --- | ---: |')
    for name, us in rows:
        print(f'| {name} | {us:.1f} |')
    print()
    print(f'| process_bag end to end (hybrid, pairing all), {args.process_repeats} runs each '
          '| exposures/s (best) | exposures/s (median) | µs / exposure (best) |')
    print('| --- | ---: | ---: | ---: |')
    for label in labels:
        best, median = min(runs[label]), sorted(runs[label])[len(runs[label]) // 2]
        print(f'| {label} | {exposures / best:.0f} | {exposures / median:.0f} '
              f'| {best / exposures * 1e6:.1f} |')
    print()
    print(f'same final estimate old/new/new with the Python wire readers: {same}')
    return 0 if same else 1


if __name__ == '__main__':
    sys.exit(main())
