"""Bag throughput benchmark: ``simulate`` and ``process`` of a paper-scenario bag, on one core.

``python -m startracker_align.benchmarks.throughput`` or ``startracker-align bench --bags``::

    --exposures N      exposures in the benchmark bag (default 3000: 5 min at 10 Hz)
    --out DIR          where bench_bags.json and bench_bags_profile.txt go (default bench_out)
    --profile-top K    functions listed from the cProfile of ``process`` (default 20)
    --no-pin           do not pin the process to one CPU core
    --no-baseline      do not run release 0.1.0 side by side

What is measured (wall time of this process, pinned to one core with ``sched_setaffinity``
unless ``--no-pin``, the one that was idle longest just before; the machine may be shared, so
the figures are what this run saw):

* ``simulate``: :func:`startracker_align.offline.simulate.write_scenario_bag` of the paper
  scenario (two trackers, 5 and 10 stars per exposure) for mcap and sqlite3: simulator, message
  building, rclpy serialisation, storage writes.
* ``process``: :func:`startracker_align.offline.process.process_bag` of the mcap bag with the
  alignment parameters of ``config/alignment.yaml``, for pairing ``all`` and ``paper`` and the
  estimators ``hybrid`` (the default), ``guaranteed`` and ``gls``, with the built-in CDR reader
  (the default) and, for comparison, rclpy's deserialiser; one run each, the shorter of two
  for the configurations whose stages are timed.
* where the time of ``process`` goes: each stage alone over the same messages, in the same
  order -- bag read (:meth:`BagReader.raw_messages`, as ``process`` reads), decoding with
  every check in one step (the wire batch readers ``quaternion_stamped_batch_cdr`` /
  ``stars_batch_cdr_as`` of the CDR bytes as ``process`` calls them through
  :meth:`EngineFeed.many_cdr_into`; printed under the table for comparison: the two steps of
  before -- the plain CDR reader, then the batch adapters --, the live node's one-message
  readers, and rclpy's deserialiser with the per-message adapters), the engine
  (:class:`AlignmentEngine` fed the readers' arrays with the log time as receive time, the
  proven checks not repeated, as ``EngineFeed`` feeds it) -- and the rest (``EngineFeed``
  dispatch, the loop, result bookkeeping) as the end-to-end time minus the three stages. The
  staged engine pass must end with exactly the estimate of the end-to-end run (checked: it is
  the same computation).
* release 0.1.0 side by side (:func:`baseline`): its ``process`` (commit 5b30178, unpacked from
  the git history with ``git archive``) and this version's, each in its own interpreter of the
  same venv with PYTHONPATH = its tree, on the same bag, pairing ``all`` and ``paper`` with
  each version's default estimator: exposures/s of both and the ratio (target >= 10x). If
  0.1.0 cannot read the current ``simulate``'s bag, both read a bag of 0.1.0's ``simulate``.
  Without git history (an install from a wheel or sdist) the baseline is skipped with one line.
* the per-scalar-update cost of the observers (``core.observers.guaranteed_step``, the hot
  loop, and the numpy API), as the main benchmark prints it
  (:func:`startracker_align.benchmarks.update_cost.scalar_update_cost_us`).
* the extrapolated time of a 24-hour bag at 10 Hz (864 000 exposures) against the target of
  2 minutes (>= 7200 exposures/s with pairing ``all``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
import contextlib
import cProfile
import dataclasses
import io
import json
import os
from pathlib import Path
import pstats
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from typing import Any

import numpy as np

from startracker_align.bags import BagMessage, decode_tracker_message, deserialize, open_bag
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, PairUpdate
from startracker_align.core.simulator import load_scenario
from msg_adapters import (
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    star_cloud_stamp_ns,
)
from startracker_align.benchmarks.update_cost import scalar_update_cost_us
from startracker_align.core.types import StarFrame
from startracker_align.feed import (ATTITUDE_FRAME_ID, _ADAPTERS_PROVE_QUATERNION,
                                    _BATCH_PROVES_STARS, _cloud_frames_cdr, star_frame)
from msg_adapters.batch import pointcloud2_batch, quaternion_stamped_batch
from msg_adapters.wire import (quaternion_stamped_batch_cdr, quaternion_stamped_from_cdr,
                               stars_from_cdr)
from startracker_align.offline.process import BATCH_MESSAGES, OfflineResult, process_bag
from startracker_align.offline.simulate import write_scenario_bag

#: Exposures in the benchmark bag by default (5 minutes of the paper scenario at 10 Hz).
DEFAULT_EXPOSURES = 3000
#: A 24-hour bag at 10 Hz.
DAY_EXPOSURES = 864_000
#: The target time for processing :data:`DAY_EXPOSURES`, s.
TARGET_S = 120.0
#: The target throughput, exposures/s (pairing ``all``).
TARGET_EXPOSURES_PER_S = DAY_EXPOSURES / TARGET_S
#: (pairing, estimator, decoder) of the end-to-end ``process`` runs; the first is the default.
PROCESS_RUNS: tuple[tuple[str, str, str], ...] = (
    ('all', 'hybrid', 'builtin'),
    ('paper', 'hybrid', 'builtin'),
    ('all', 'guaranteed', 'builtin'),
    ('paper', 'guaranteed', 'builtin'),
    ('all', 'gls', 'builtin'),
    ('paper', 'gls', 'builtin'),
    ('all', 'hybrid', 'rclpy'),
)
#: (pairing, estimator) whose stages are timed one by one.
STAGED_RUNS: tuple[tuple[str, str], ...] = (('all', 'hybrid'), ('paper', 'hybrid'))
#: Repeats of the cheap stages (read, deserialise, adapters); the minimum is reported.
CHEAP_STAGE_REPEATS = 3
#: Runs of the engine alone and of the end-to-end process for :data:`STAGED_RUNS`.
STAGED_REPEATS = 2


# --------------------------------------------------------------------------------------------
# set-up
# --------------------------------------------------------------------------------------------


def paper_config(pairing: str = 'all', estimator: str = 'hybrid') -> AlignmentConfig:
    """``config/alignment.yaml`` (the paper scenario's node parameters) with ``pairing`` and
    ``estimator`` replaced.

    Raises:
        FileNotFoundError: the file is neither in the source tree nor installed.
        ValueError: unknown pairing or estimator.
    """
    from startracker_align.demo import config_path

    base = AlignmentConfig.from_yaml(config_path('alignment.yaml'))
    params = {'pairing': pairing, 'estimator': estimator}
    AlignmentConfig.from_params(params)  # validates the two values (ValueError naming the key)
    return dataclasses.replace(base, **params)


def _idle_ticks() -> dict[int, int]:
    """Idle + iowait ticks per CPU from ``/proc/stat`` (empty where there is none)."""
    out = {}
    try:
        with open('/proc/stat', encoding='ascii') as f:
            for line in f:
                name, *ticks = line.split()
                if name.startswith('cpu') and name[3:].isdigit():
                    out[int(name[3:])] = int(ticks[3]) + int(ticks[4])
    except (OSError, ValueError, IndexError):
        return {}
    return out


def least_busy_cpu(allowed: set[int], sample_s: float = 0.3) -> int:
    """The CPU of ``allowed`` that was idle longest over ``sample_s`` (the machine may be
    shared); the lowest-numbered one if ``/proc/stat`` cannot tell."""
    before = _idle_ticks()
    time.sleep(sample_s)
    after = _idle_ticks()
    idle = {c: after[c] - before[c] for c in allowed if c in before and c in after}
    return max(sorted(idle), key=lambda c: idle[c]) if idle else min(allowed)


@contextlib.contextmanager
def one_core(enabled: bool) -> Iterator[str]:
    """Pin this process (every thread) to the least busy CPU; restore the mask afterwards.

    Yields a description of the pinning for the report.
    """
    if not enabled or not hasattr(os, 'sched_setaffinity'):
        yield 'not pinned'
        return
    before = os.sched_getaffinity(0)
    cpu = least_busy_cpu(before)
    os.sched_setaffinity(0, {cpu})
    try:
        yield f'pinned to CPU {cpu} (of {len(before)} allowed)'
    finally:
        os.sched_setaffinity(0, before)


def _timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _best(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Shortest of ``repeats`` runs of ``fn`` and the last result."""
    best, out = float('inf'), None
    for _ in range(repeats):
        dt, out = _timed(fn)
        best = min(best, dt)
    return best, out


# --------------------------------------------------------------------------------------------
# the measurements
# --------------------------------------------------------------------------------------------


def time_simulate(exposures: int, storage: str, out: Path) -> float:
    """Seconds to write ``exposures`` exposures of the paper scenario to bag ``out``."""
    scenario = load_scenario('paper')
    duration_s = exposures * scenario.period_ns / 1e9
    dt, counts = _timed(lambda: write_scenario_bag(scenario, duration_s, out, storage))
    written = min(counts.values())
    if written != exposures:
        raise RuntimeError(f'simulate wrote {written} exposures per topic, expected {exposures}')
    return dt


@dataclasses.dataclass
class Stages:
    """Seconds spent in each stage of ``process`` (each stage timed alone)."""

    read_s: float
    #: decoding with every check, one step (the wire batch readers)
    decode_s: float
    engine_s: float
    total_s: float

    @property
    def rest_s(self) -> float:
        """End-to-end minus the three stages: EngineFeed dispatch, loop, bookkeeping."""
        return self.total_s - self.read_s - self.decode_s - self.engine_s


def _tracker(topic: str) -> str:
    return topic.split('/')[1]


def time_read(bag: Path, cfg: AlignmentConfig) -> tuple[float, list[BagMessage]]:
    """Bag read alone, open included, as ``process`` reads it (:meth:`BagReader.raw_messages`:
    plain ``(topic, bytes, log_time_ns)``; best of :data:`CHEAP_STAGE_REPEATS`); returns that
    time and the tracker messages in log-time order as :class:`BagMessage` (read once more,
    not timed: the other stages' comparisons need each message's type)."""
    topics = [f'/{n}/{k}' for n in cfg.all_trackers for k in ('attitude', 'stars')]

    def read_raw() -> list[tuple[str, bytes, int]]:
        with open_bag(bag) as reader:
            return list(reader.raw_messages(topics))

    read_s, _ = _best(read_raw, CHEAP_STAGE_REPEATS)
    with open_bag(bag) as reader:
        return read_s, list(reader.messages(topics))


def time_decode(msgs: list[BagMessage], decoder: str) -> tuple[float, list[Any]]:
    """Deserialisation alone with ``decoder`` (``builtin`` or a :func:`deserialize` decoder),
    best of :data:`CHEAP_STAGE_REPEATS`."""
    if decoder == 'builtin':
        def decode_all() -> list[Any]:
            return [decode_tracker_message(m.msgtype, m.cdr_bytes) for m in msgs]
    else:
        def decode_all() -> list[Any]:
            return [deserialize(m.msgtype, m.cdr_bytes, decoder) for m in msgs]  # type: ignore
    return _best(decode_all, CHEAP_STAGE_REPEATS)


def _engine_inputs(msgs: list[BagMessage], chunk: range, values: dict[int, Any], what: str
                   ) -> list[tuple[Any, ...]]:
    """``(kind, tracker, stamp_ns, q_xyzw | StarFrame, log_time_ns)`` of the messages
    ``chunk`` from the readers' ``values`` (``(stamp_ns, q | StarArrays)`` by index); every
    message of the benchmark bag must be read (``what``: the readers' word for it)."""
    out: list[tuple[Any, ...]] = []
    for i in chunk:
        m, v = msgs[i], values[i]
        if v is None:
            raise RuntimeError(f'message {i} of the benchmark bag is not {what}')
        kind = 'attitude' if m.topic.endswith('/attitude') else 'stars'
        # (the batch CDR readers of process give the StarFrame itself: _cloud_frames_cdr)
        value = v[1] if kind == 'attitude' or isinstance(v[1], StarFrame) else star_frame(v[1])
        out.append((kind, _tracker(m.topic), v[0], value, m.log_time_ns))
    return out


def time_adapters(msgs: list[BagMessage], decoded: list[Any], cfg: AlignmentConfig,
                  batch: bool = True) -> tuple[float, list[tuple[Any, ...]]]:
    """The msg_adapters alone (best of :data:`CHEAP_STAGE_REPEATS`): with ``batch``, the batch
    adapters as ``process`` calls them (:meth:`EngineFeed.many`, :data:`BATCH_MESSAGES` at a
    time), else the per-message adapters as the live node's :class:`EngineFeed` calls them.

    Returns the time and the engine's inputs in bag order:
    ``(kind, tracker, stamp_ns, q_xyzw | StarFrame, log_time_ns)``.
    """
    max_points = cfg.max_stars_per_frame

    def adapt_batches() -> list[tuple[Any, ...]]:
        out: list[tuple[Any, ...]] = []
        for start in range(0, len(msgs), BATCH_MESSAGES):
            chunk = range(start, min(start + BATCH_MESSAGES, len(msgs)))
            groups: dict[str, list[int]] = {}
            for i in chunk:
                groups.setdefault(msgs[i].topic, []).append(i)
            values: dict[int, Any] = {}
            for topic, idx in groups.items():
                batch_msgs = [decoded[i] for i in idx]
                read: list[Any]
                if topic.endswith('/attitude'):
                    read = list(quaternion_stamped_batch(batch_msgs, ATTITUDE_FRAME_ID))
                else:
                    read = list(pointcloud2_batch(batch_msgs, _tracker(topic), max_points))
                values.update(zip(idx, read))
            out += _engine_inputs(msgs, chunk, values, 'batch-valid')
        return out

    def adapt_all() -> list[tuple[Any, ...]]:
        out = []
        for m, msg in zip(msgs, decoded):
            tracker = _tracker(m.topic)
            if m.topic.endswith('/attitude'):
                stamp_ns, q = quaternion_stamped_to_numpy(msg, expected_frame_id=ATTITUDE_FRAME_ID)
                out.append(('attitude', tracker, stamp_ns, q, m.log_time_ns))
            else:
                stars = star_frame(pointcloud2_to_stars(msg, expected_frame_id=tracker,
                                                        max_points=max_points))
                out.append(('stars', tracker, star_cloud_stamp_ns(msg), stars, m.log_time_ns))
        return out

    return _best(adapt_batches if batch else adapt_all, CHEAP_STAGE_REPEATS)


def time_wire(msgs: list[BagMessage], cfg: AlignmentConfig, batch: bool = True
              ) -> tuple[float, list[tuple[Any, ...]]]:
    """Decoding with every check in one step (best of :data:`CHEAP_STAGE_REPEATS`): with
    ``batch``, the wire batch readers as ``process`` calls them (:meth:`EngineFeed.many_cdr`,
    :data:`BATCH_MESSAGES` at a time), else the one-message readers of the live node
    (:meth:`EngineFeed.attitude_cdr` / :meth:`EngineFeed.stars_cdr`).

    Returns the time and the engine's inputs in bag order, as :func:`time_adapters`.
    """
    max_points = cfg.max_stars_per_frame

    def one(m: BagMessage) -> Any:
        if m.topic.endswith('/attitude'):
            return quaternion_stamped_from_cdr(m.cdr_bytes, ATTITUDE_FRAME_ID)
        return stars_from_cdr(m.cdr_bytes, _tracker(m.topic), max_points)

    def read_chunk(chunk: range) -> dict[int, Any]:
        groups: dict[str, list[int]] = {}
        for i in chunk:
            groups.setdefault(msgs[i].topic, []).append(i)
        values: dict[int, Any] = {}
        for topic, idx in groups.items():
            raws = [msgs[i].cdr_bytes for i in idx]
            read: list[Any]
            if topic.endswith('/attitude'):
                read = quaternion_stamped_batch_cdr(raws, ATTITUDE_FRAME_ID)
            else:
                read = _cloud_frames_cdr(raws, _tracker(topic), max_points)
            values.update(zip(idx, read))
        return values

    def read_all() -> list[tuple[Any, ...]]:
        out: list[tuple[Any, ...]] = []
        for start in range(0, len(msgs), BATCH_MESSAGES):
            chunk = range(start, min(start + BATCH_MESSAGES, len(msgs)))
            values = read_chunk(chunk) if batch else {i: one(msgs[i]) for i in chunk}
            out += _engine_inputs(msgs, chunk, values, 'wire-valid')
        return out

    return _best(read_all, CHEAP_STAGE_REPEATS)


def time_engine(cfg: AlignmentConfig, adapted: list[tuple[Any, ...]]
                ) -> tuple[float, PairUpdate | None]:
    """The engine alone (a new one) fed the adapted inputs; returns the time and the last
    update."""
    def run() -> PairUpdate | None:
        engine = AlignmentEngine(cfg)
        last = None
        add = {'attitude': engine.add_attitude, 'stars': engine.add_stars}
        # the value checks the readers proved are not made again, as EngineFeed feeds them
        proven = {'attitude': _ADAPTERS_PROVE_QUATERNION, 'stars': _BATCH_PROVES_STARS}
        for kind, tracker, stamp_ns, value, log_ns in adapted:
            for update in add[kind](tracker, stamp_ns, value, log_ns,
                                    prevalidated=proven[kind]):
                last = update
            engine.take_fused_attitudes()
        return last

    return _timed(run)


def time_process(bag: Path, cfg: AlignmentConfig, decoder: str) -> tuple[float, OfflineResult]:
    """End-to-end :func:`process_bag`."""
    return _timed(lambda: process_bag(bag, cfg, decoder))


def profile_process(bag: Path, cfg: AlignmentConfig, top: int) -> tuple[str, list[dict]]:
    """cProfile of :func:`process_bag` (builtin decoder); the report text and the top rows."""
    prof = cProfile.Profile()
    prof.enable()
    process_bag(bag, cfg, 'builtin')
    prof.disable()
    text = io.StringIO()
    stats = pstats.Stats(prof, stream=text)
    stats.sort_stats('tottime').print_stats(top)
    stats.sort_stats('cumulative').print_stats(top)
    rows = []
    for (path, line, func), (_, ncalls, tottime, cumtime, _) in sorted(
            stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]:  # type: ignore
        rows.append({'function': f'{_short_path(path)}:{line}({func})', 'calls': ncalls,
                     'tottime_s': tottime, 'cumtime_s': cumtime})
    return text.getvalue(), rows


def _short_path(path: str) -> str:
    for marker in ('startracker_align/', 'site-packages/'):
        if marker in path:
            return path.split(marker, 1)[1] if marker == 'site-packages/' else \
                marker + path.split(marker, 1)[1]
    return path


def _same_estimate(a: PairUpdate | None, b: PairUpdate | None) -> bool:
    return a is not None and b is not None and a.stamp_ns == b.stamp_ns and \
        np.array_equal(a.misalignment_xyzw, b.misalignment_xyzw) and \
        np.array_equal(a.ellipsoid_rad2, b.ellipsoid_rad2)


# --------------------------------------------------------------------------------------------
# the release 0.1.0 baseline, side by side
# --------------------------------------------------------------------------------------------

#: The release the throughput targets are relative to, and its commit.
BASELINE_NAME = '0.1.0'
BASELINE_COMMIT = '5b30178'
#: Pairings of the side-by-side comparison (each version's default estimator).
BASELINE_PAIRINGS: tuple[str, ...] = ('all', 'paper')
#: Runs of each version per pairing; the shortest is reported.
BASELINE_REPEATS = 2
#: Target throughput ratio now / 0.1.0 (issue 11), both pairings.
TARGET_RATIO = 10.0

#: Run in a fresh interpreter for each version (PYTHONPATH = that version's tree): times its
#: own ``process_bag`` (imports excluded, best of ``repeats``) under its own
#: ``config/alignment.yaml`` with ``pairing`` replaced. Written against the API both versions
#: share (``AlignmentConfig.from_yaml``, ``process_bag(bag, cfg, decoder)``, ``PairUpdate``).
_DRIVER = r'''
import dataclasses, json, sys, time
import startracker_align
from startracker_align.core.config import AlignmentConfig
try:
    from startracker_align.offline.process import process_bag
except ImportError:  # release 0.1.0: offline is one module
    from startracker_align.offline import process_bag
bag, params, repeats, pairings = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
base = AlignmentConfig.from_yaml(params)
out = {'package': startracker_align.__file__, 'runs': []}
for pairing in pairings:
    cfg = dataclasses.replace(base, pairing=pairing)
    best = float('inf')
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = process_bag(bag, cfg, 'builtin')
        best = min(best, time.perf_counter() - t0)
    out['runs'].append({
        'pairing': pairing, 'estimator': cfg.estimator, 'seconds': best,
        'messages': res.messages, 'frames': {n: u.frames for n, u in res.final.items()},
        'misalignment_rotvec_rad': {n: [float(x) for x in u.misalignment_rotvec_rad]
                                    for n, u in res.final.items()},
    })
print(json.dumps(out))
'''


class BaselineUnavailable(Exception):
    """The 0.1.0 baseline cannot be built here (no git history, commit missing, ...)."""


def source_root() -> Path:
    """The directory holding this ``startracker_align`` package (a git checkout or not)."""
    import startracker_align

    return Path(startracker_align.__file__).resolve().parent.parent


def _git(root: Path, *args: str) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(['git', '-C', str(root), *args], capture_output=True, check=False)


def extract_release(root: Path, commit: str, dest: Path) -> Path:
    """``git archive`` of ``commit`` of the checkout at ``root`` unpacked into ``dest``.

    Raises:
        BaselineUnavailable: no git, ``root`` is not in a git checkout, or the commit is not in
            its history (a shallow clone, an sdist or wheel install).
    """
    if shutil.which('git') is None:
        raise BaselineUnavailable('git is not installed')
    if _git(root, 'rev-parse', '--git-dir').returncode != 0:
        raise BaselineUnavailable(f'{root} is not a git checkout (no .git)')
    if _git(root, 'cat-file', '-e', f'{commit}^{{commit}}').returncode != 0:
        raise BaselineUnavailable(f'commit {commit} is not in the git history of {root} '
                                  '(shallow clone?)')
    archive = _git(root, 'archive', '--format=tar', commit)
    if archive.returncode != 0:
        raise BaselineUnavailable(f'git archive {commit} failed: '
                                  f"{archive.stderr.decode(errors='replace').strip()}")
    dest.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(dest, filter='data')
    return dest


def _tree_env(tree: Path) -> dict[str, str]:
    """This environment with ``PYTHONPATH`` = ``tree`` only (so that ``startracker_align``
    resolves there, not to the editable install or a caller's PYTHONPATH)."""
    env = dict(os.environ)
    env['PYTHONPATH'] = str(tree)
    env.pop('STARTRACKER_ALIGN_KERNELS', None)
    return env


def run_version(tree: Path, bag: Path, params: Path, pairings: tuple[str, ...],
                repeats: int) -> dict[str, Any]:
    """The :data:`_DRIVER` of the version in ``tree`` on ``bag`` (same interpreter, same venv,
    same CPU mask as this process).

    Raises:
        RuntimeError: the driver failed (its stderr's last line) or imported another tree.
    """
    proc = subprocess.run(
        [sys.executable, '-c', _DRIVER, str(bag), str(params), str(repeats), *pairings],
        env=_tree_env(tree), cwd=str(tree), capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ['(no output)'])[-1]
        raise RuntimeError(f'process of {tree.name} failed on {bag.name}: {last}')
    out: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    if not Path(out['package']).resolve().is_relative_to(tree.resolve()):
        raise RuntimeError(f"{tree.name}: imported {out['package']}, not the tree's package")
    return out


def simulate_with(tree: Path, exposures: int, out: Path) -> Path:
    """Bag ``out`` of ``exposures`` exposures of the paper scenario written by the ``simulate``
    command of the version in ``tree``."""
    duration_s = exposures * load_scenario('paper').period_ns / 1e9
    proc = subprocess.run(
        [sys.executable, '-m', 'startracker_align.cli', 'simulate', '--duration',
         repr(duration_s), '--out', str(out)],
        env=_tree_env(tree), cwd=str(tree), capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ['(no output)'])[-1]
        raise RuntimeError(f'simulate of {tree.name} failed: {last}')
    return out


def _reads_every_exposure(run: dict[str, Any], exposures: int) -> bool:
    return all(frames == exposures for r in run['runs'] for frames in r['frames'].values()) \
        and all(r['frames'] for r in run['runs'])


def baseline(bag: Path, exposures: int, workdir: Path, log: Callable[[str], None],
             repeats: int = BASELINE_REPEATS,
             pairings: tuple[str, ...] = BASELINE_PAIRINGS) -> dict[str, Any]:
    """``process`` of release 0.1.0 and of this version side by side on the same bag.

    Release 0.1.0 is unpacked from the git history (:data:`BASELINE_COMMIT`) into ``workdir``;
    each version runs in its own interpreter (this one's executable, PYTHONPATH = its tree)
    under its own ``config/alignment.yaml`` and default estimator. If 0.1.0 cannot read the
    current ``simulate``'s ``bag`` (fails, or uses fewer exposures than there are), both read a
    bag written by 0.1.0's own ``simulate`` instead.

    Returns:
        ``{'available': False, 'reason': ...}`` when the baseline cannot be built, else
        ``{'available': True, 'bag': 'current simulate' | '0.1.0 simulate', 'rows': [...]}``
        with a row per pairing: ``pairing``, ``estimator_baseline``, ``estimator_now``,
        ``baseline_per_s``, ``now_per_s``, ``ratio``, ``frames_baseline``, ``frames_now``.
    """
    root = source_root()
    try:
        old = extract_release(root, BASELINE_COMMIT, workdir / f'release_{BASELINE_NAME}')
    except BaselineUnavailable as exc:
        return {'available': False, 'reason': str(exc)}
    now_tree = root
    log(f'baseline: process of {BASELINE_NAME} ({BASELINE_COMMIT}) on the current bag')
    bag_source = 'current simulate'
    try:
        before = run_version(old, bag, old / 'config' / 'alignment.yaml', pairings, repeats)
        usable = _reads_every_exposure(before, exposures)
        why = f'{BASELINE_NAME} used fewer exposures than the bag holds'
    except RuntimeError as exc:
        usable, why = False, str(exc)
    if not usable:
        log(f'baseline: {why}; both versions read a bag of {BASELINE_NAME} simulate')
        bag = simulate_with(old, exposures, workdir / f'paper_{BASELINE_NAME}_simulate')
        bag_source = f'{BASELINE_NAME} simulate ({why})'
        before = run_version(old, bag, old / 'config' / 'alignment.yaml', pairings, repeats)
    log('baseline: process of this version on the same bag')
    from startracker_align.demo import config_path

    after = run_version(now_tree, bag, Path(config_path('alignment.yaml')), pairings, repeats)
    rows = []
    for b, a in zip(before['runs'], after['runs']):
        rows.append({
            'pairing': a['pairing'], 'estimator_baseline': b['estimator'],
            'estimator_now': a['estimator'],
            'baseline_per_s': exposures / b['seconds'], 'now_per_s': exposures / a['seconds'],
            'ratio': b['seconds'] / a['seconds'],
            'frames_baseline': b['frames'], 'frames_now': a['frames'],
        })
    return {'available': True, 'bag': bag_source, 'commit': BASELINE_COMMIT, 'rows': rows}


def baseline_report(base: dict[str, Any] | None) -> list[str]:
    """The side-by-side table of :func:`baseline` (or the line saying why it was skipped)."""
    if base is None:
        return [f'{BASELINE_NAME} baseline: not run (--no-baseline)']
    if not base['available']:
        return [f"{BASELINE_NAME} baseline skipped: {base['reason']}"]
    lines = [f'### `process` {BASELINE_NAME} ({base["commit"]}) vs now: same bag '
             f"({base['bag']}), same machine, same run", '',
             f'| pairing | estimator {BASELINE_NAME} / now | {BASELINE_NAME} exposures/s | '
             f'now exposures/s | ratio | target (≥ {TARGET_RATIO:.0f}×) |',
             '|---|---|---|---|---|---|']
    for r in base['rows']:
        verdict = 'PASS' if r['ratio'] >= TARGET_RATIO else 'FAIL'
        lines.append(f"| {r['pairing']} | {r['estimator_baseline']} / {r['estimator_now']} | "
                     f"{r['baseline_per_s']:.0f} | {r['now_per_s']:.0f} | {r['ratio']:.2f}× | "
                     f'{verdict} |')
    lines += ['', f'(each version in its own interpreter, PYTHONPATH = its tree, same venv; '
                  f'`process_bag` alone, imports excluded, shortest of {BASELINE_REPEATS} runs)']
    return lines


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------


def _day(rate: float) -> str:
    seconds = DAY_EXPOSURES / rate
    return f'{seconds / 60:.1f} min' if seconds < 5400 else f'{seconds / 3600:.2f} h'


def run(exposures: int, workdir: Path, profile_top: int, log: Callable[[str], None],
        with_baseline: bool = True) -> dict[str, Any]:
    """Every measurement; returns the JSON-able results (``'baseline'``: :func:`baseline`,
    ``None`` without ``with_baseline``)."""

    results: dict[str, Any] = {'exposures': exposures, 'simulate': [], 'process': [],
                               'stages': [], 'read_by_storage': {}}
    bags = {}
    for storage in ('mcap', 'sqlite3'):
        log(f'simulate {storage}: {exposures} exposures')
        bag = workdir / f'paper_{storage}'
        dt = time_simulate(exposures, storage, bag)
        bags[storage] = bag
        results['simulate'].append({'storage': storage, 'seconds': dt,
                                    'exposures_per_s': exposures / dt})
    bag = bags['mcap']
    for storage, path in bags.items():
        def read(path: Path = path) -> int:
            with open_bag(path) as reader:
                return sum(1 for _ in reader.messages())

        read_s, _ = _best(read, CHEAP_STAGE_REPEATS)
        results['read_by_storage'][storage] = read_s / exposures * 1e6

    # first, so that every module the end-to-end runs need is imported and warm
    log('stages: bag read, decoding (one step; two steps, per message, rclpy for comparison)')
    read_s, msgs = time_read(bag, paper_config())
    decode_s, adapted = time_wire(msgs, paper_config())
    results['wire_live_us'] = time_wire(msgs, paper_config(), batch=False)[0] / exposures * 1e6
    plain_s, decoded = time_decode(msgs, 'builtin')
    results['two_step_us'] = (plain_s + time_adapters(msgs, decoded, paper_config())[0]) \
        / exposures * 1e6
    rclpy_s, decoded = time_decode(msgs, 'rclpy')
    results['rclpy_per_message_us'] = (
        rclpy_s + time_adapters(msgs, decoded, paper_config(), batch=False)[0]) / exposures * 1e6
    del msgs, decoded

    finals: dict[tuple[str, str, str], PairUpdate] = {}
    for pairing, estimator, decoder in PROCESS_RUNS:
        log(f'process: pairing {pairing}, estimator {estimator}, decoder {decoder}')
        cfg = paper_config(pairing, estimator)
        dt, res = time_process(bag, cfg, decoder)
        finals[(pairing, estimator, decoder)] = res.final['st2']
        results['process'].append({
            'pairing': pairing, 'estimator': estimator, 'decoder': decoder, 'seconds': dt,
            'exposures_per_s': exposures / dt, 'frames': res.final['st2'].frames,
            'day_s': DAY_EXPOSURES / (exposures / dt),
        })
    results['decoders_identical'] = _same_estimate(finals[('all', 'hybrid', 'builtin')],
                                                   finals[('all', 'hybrid', 'rclpy')])

    for pairing, estimator in STAGED_RUNS:
        log(f'stages: engine alone, pairing {pairing}, estimator {estimator}')
        cfg = paper_config(pairing, estimator)
        # engine alone and end-to-end alternately, the shortest of each: the rest is their
        # difference, so both should see the same machine
        row = next(r for r in results['process']
                   if (r['pairing'], r['estimator'], r['decoder']) ==
                   (pairing, estimator, 'builtin'))
        total = row['seconds']
        engine_s = float('inf')
        for repeat in range(STAGED_REPEATS):
            dt, last = time_engine(cfg, adapted)
            engine_s = min(engine_s, dt)
            if repeat:
                total = min(total, time_process(bag, cfg, 'builtin')[0])
        row.update(seconds=total, exposures_per_s=exposures / total,
                   day_s=DAY_EXPOSURES * total / exposures)
        st = Stages(read_s, decode_s, engine_s, total)
        results['stages'].append({
            'pairing': pairing, 'estimator': estimator,
            **{k: v / exposures * 1e6 for k, v in (
                ('read_us', st.read_s), ('decode_us', st.decode_s), ('engine_us', st.engine_s),
                ('rest_us', st.rest_s), ('total_us', st.total_s))},
            'engine_matches_process': _same_estimate(last, finals[(pairing, estimator,
                                                                   'builtin')]),
        })

    results['baseline'] = baseline(bag, exposures, workdir, log) if with_baseline else None

    log('observers: per-scalar-update cost')
    results['scalar_update_us'] = scalar_update_cost_us()

    log('profile of process (pairing all, estimator hybrid)')
    text, rows = profile_process(bag, paper_config(), profile_top)
    results['profile_text'] = text
    results['profile_top'] = rows
    return results


def checks(results: dict[str, Any]) -> list[tuple[str, bool]]:
    """The PASS/FAIL rows printed under the tables: the decoders and the staged pass agree."""
    out = [('built-in reader and rclpy give the identical estimate',
            bool(results['decoders_identical']))]
    out += [(f"staged engine pass ({s['pairing']}/{s['estimator']}) ends at the end-to-end "
             'estimate', bool(s['engine_matches_process'])) for s in results['stages']]
    return out


def failed_targets(results: dict[str, Any]) -> list[str]:
    """Every FAIL of the report: a ``process`` row under pairing ``all`` short of the 2-min
    target (``TARGET_EXPOSURES_PER_S``) and every failed check."""
    failed = [f"process {r['pairing']}/{r['estimator']}/{r['decoder']} 2-min target "
              f"({r['exposures_per_s']:.0f} exposures/s < {TARGET_EXPOSURES_PER_S:.0f})"
              for r in results['process']
              if r['pairing'] == 'all' and r['exposures_per_s'] < TARGET_EXPOSURES_PER_S]
    base = results.get('baseline')
    if base and base['available']:
        failed += [f"process {r['pairing']}/{r['estimator_now']} vs {BASELINE_NAME}: "
                   f"{r['ratio']:.2f}× < {TARGET_RATIO:.0f}×"
                   for r in base['rows'] if r['ratio'] < TARGET_RATIO]
    return failed + [what for what, ok in checks(results) if not ok]


def report(results: dict[str, Any], pinning: str) -> str:
    """The markdown tables of :func:`run`'s results."""
    n = results['exposures']
    lines = [f'## Bag throughput (paper scenario, {n} exposures per bag, {pinning})', '']
    lines += ['| command | storage / pairing | estimator | decoder | exposures/s | µs/exposure '
              '| 24 h bag (864 000 exposures) | 2-min target (≥ 7200/s) |',
              '|---|---|---|---|---|---|---|---|']
    for r in results['simulate']:
        rate = r['exposures_per_s']
        lines.append(f"| simulate | {r['storage']} | – | – | {rate:.0f} | {1e6 / rate:.0f} | "
                     f'{_day(rate)} | – |')
    for r in results['process']:
        rate = r['exposures_per_s']
        verdict = ('PASS' if rate >= TARGET_EXPOSURES_PER_S else
                   f'FAIL ({TARGET_EXPOSURES_PER_S / rate:.0f}× short)')
        lines.append(f"| process | {r['pairing']} | {r['estimator']} | {r['decoder']} | "
                     f'{rate:.0f} | {1e6 / rate:.0f} | {_day(rate)} | '
                     f"{verdict if r['pairing'] == 'all' else '–'} |")
    lines += [''] + baseline_report(results.get('baseline'))
    lines += ['', '### Where the time of `process` goes (µs per exposure, each stage alone)', '',
              '| pairing | estimator | bag read | decode + checks (one step) | engine | '
              'EngineFeed + loop | total |', '|---|---|---|---|---|---|---|']
    for s in results['stages']:
        total = s['total_us']

        def cell(key: str, s: dict = s, total: float = total) -> str:
            return f'{s[key]:.0f} ({100 * s[key] / total:.0f} %)'
        lines.append(f"| {s['pairing']} | {s['estimator']} | {cell('read_us')} | "
                     f"{cell('decode_us')} | {cell('engine_us')} | "
                     f"{cell('rest_us')} | {total:.0f} |")
    lines.append('')
    lines.append('(EngineFeed + loop = end-to-end minus the three stages, each the shortest of '
                 'several runs: dispatch, bookkeeping and timing noise; near zero or negative '
                 'means too small to measure.)')
    lines.append('')
    reads = ', '.join(f'{k} {v:.0f} µs/exposure' for k, v in results['read_by_storage'].items())
    lines.append('decode + checks instead: one message at a time (the live node\'s wire '
                 f"readers) {results['wire_live_us']:.0f} µs/exposure; in two steps (the plain "
                 f"CDR reader, then the batch adapters: before) {results['two_step_us']:.0f}; "
                 'rclpy\'s deserialiser and the per-message adapters '
                 f"{results['rclpy_per_message_us']:.0f}. Bag read alone (open included): "
                 f'{reads}.')
    for what, ok in checks(results):
        lines.append(f"{'PASS' if ok else 'FAIL'}  {what}")
    cost = results['scalar_update_us']
    costs = ', '.join(f'{k} {v:.2f} µs' for k, v in cost.items())
    lines += ['', f'per-scalar-update cost: {costs}']
    step = next((v for k, v in cost.items() if k.startswith('guaranteed_step')), None)
    if step is not None:
        lines.append(f'  pairing all, 5 × 10 = 50 scalar updates per exposure: {50 * step:.0f} '
                     f'µs/exposure in guaranteed_step; pairing paper, 5: {5 * step:.0f} µs')
    lines += ['', '### cProfile of `process` (pairing all, estimator hybrid), top by own time',
              '', '| function | calls | own s | cumulative s |', '|---|---|---|---|']
    for r in results['profile_top']:
        lines.append(f"| `{r['function']}` | {r['calls']} | {r['tottime_s']:.3f} | "
                     f"{r['cumtime_s']:.3f} |")
    return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='startracker-align bench --bags',
                                description=__doc__.split('\n')[0])
    p.add_argument('--exposures', type=int, default=DEFAULT_EXPOSURES,
                   help=f'exposures in the benchmark bag (default {DEFAULT_EXPOSURES})')
    p.add_argument('--out', type=Path, default=Path('bench_out'),
                   help='directory of bench_bags.json and bench_bags_profile.txt')
    p.add_argument('--profile-top', type=int, default=20, metavar='K',
                   help='functions listed from the profile (default 20)')
    p.add_argument('--no-pin', action='store_true', help='do not pin to one CPU core')
    p.add_argument('--no-baseline', action='store_true',
                   help=f'skip the side-by-side run of release {BASELINE_NAME}')
    p.add_argument('--check', action='store_true', help='exit 1 when a target row FAILs')
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the tables, write the JSON and the full profile."""
    args = build_parser().parse_args(argv)
    if args.exposures < 10:
        build_parser().error(f'--exposures must be >= 10, got {args.exposures}')
    t0 = time.perf_counter()

    def log(text: str) -> None:
        print(f'  [{time.perf_counter() - t0:5.1f} s] {text}', file=sys.stderr, flush=True)

    workdir = Path(tempfile.mkdtemp(prefix='startracker_align-bench_bags-'))
    try:
        with one_core(not args.no_pin) as pinning:
            results = run(args.exposures, workdir, args.profile_top, log,
                          with_baseline=not args.no_baseline)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    print(report(results, pinning))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / 'bench_bags_profile.txt').write_text(results.pop('profile_text'),
                                                     encoding='utf-8')
    results['pinning'] = pinning
    (args.out / 'bench_bags.json').write_text(json.dumps(results, indent=1), encoding='utf-8')
    print(f'\nbag benchmark in {time.perf_counter() - t0:.1f} s; wrote '
          f"{args.out / 'bench_bags.json'}, {args.out / 'bench_bags_profile.txt'}",
          file=sys.stderr)
    failed = failed_targets(results)
    if args.check and failed:
        print(f'bench --bags --check: {len(failed)} target(s) FAIL: ' + '; '.join(failed),
              file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
