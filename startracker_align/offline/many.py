"""``startracker-align process BAG [BAG ...] --output-dir DIR``: many bags, each on its own.

Every bag is one :class:`BagJob`, run by :func:`process_one` -- :func:`process_bag` then
:func:`write_outputs`, exactly what the single-bag command does, so the files of a bag are the
same byte for byte -- and reported as one :class:`BagOutcome`. A bag that fails (unreadable,
wrong topics, no usable exposure, an output that cannot be written, even a bug) becomes a failed
outcome with a one-line reason; the other bags go on.

Three ways to run the jobs, all with the same outcomes:

* :func:`run_serial`: in this process, one after the other (``--jobs 1``);
* :func:`run_local`: a pool of local worker processes (``--jobs N``), started with the
  ``forkserver`` method: each worker is forked from a fresh server interpreter, never from
  this process, whose rclpy / DDS state (and its threads) must not be inherited by a fork.
  Measured (2 bags of 10 and 20 exposures, 2 workers, 2 shared cores): the pool costs about
  1.1 s more than plain ``fork`` with ``spawn`` and about 0.5 s with ``forkserver``; the
  files are the same byte for byte with all three;
* :func:`run_dask`: the workers of a ``dask.distributed`` scheduler (``--scheduler ADDRESS``),
  an optional dependency (``pip install .[cluster]``), imported only here.

Output names (:func:`bag_outputs`): ``DIR/<bag>.json``, ``DIR/<bag>.history.csv``,
``DIR/<bag>.attitude.csv``, ``DIR/<bag>.png``, where ``<bag>`` is the bag directory's name, or
the storage file's name without ``.mcap`` / ``.db3``.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
import concurrent.futures
import concurrent.futures.process
from dataclasses import dataclass
import multiprocessing
import os
import time

from startracker_align.bags import BagError
from startracker_align.core.atomic import remove_temporaries
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.errors import one_line
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.offline.process import ProcessError, process_bag, write_outputs

#: Start method of the local worker processes (see the module docstring).
START_METHOD = 'forkserver'
#: Suffixes of bare storage files, dropped from the output names.
STORAGE_SUFFIXES = ('.mcap', '.db3')
#: Seconds to wait for a dask scheduler to answer.
SCHEDULER_TIMEOUT_S = 30.0


class SchedulerError(Exception):
    """The dask scheduler cannot be used (``distributed`` missing, address unreachable)."""


@dataclass(frozen=True)
class BagOutputs:
    """The files written for one bag (absolute paths; None: not asked for)."""

    json: str
    history: str | None = None
    attitude: str | None = None
    plot: str | None = None

    def paths(self) -> list[str]:
        """Every path asked for, the JSON first."""
        return [p for p in (self.json, self.history, self.attitude, self.plot) if p is not None]


@dataclass(frozen=True)
class BagJob:
    """One bag to process.

    Attributes:
        bag: the bag as given on the command line; recorded in the JSON as the single-bag
            command records it.
        bag_path: the absolute path the worker opens (a worker may run in another directory).
        cfg: the alignment configuration.
        decoder: CDR decoder name (``process --decoder``).
        outputs: where the results go.
    """

    bag: str
    bag_path: str
    cfg: AlignmentConfig
    decoder: str
    outputs: BagOutputs


@dataclass(frozen=True)
class TrackerSummary:
    """The final estimate of one aligned tracker of a bag, for the summary table."""

    tracker: str
    reference: str
    frames: int
    theta_arcsec: tuple[float, float, float]
    largest_semi_axis_arcsec: float


@dataclass(frozen=True)
class BagOutcome:
    """What became of one bag.

    Attributes:
        bag: the bag as given.
        error: one-line reason of the failure; ``''`` when the bag succeeded.
        trackers: final estimate per aligned tracker (empty on failure).
        messages: tracker messages fed (0 on failure).
        wall_s: seconds the worker spent on the bag.
    """

    bag: str
    error: str
    trackers: tuple[TrackerSummary, ...] = ()
    messages: int = 0
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        """True when the bag was processed and its files written."""
        return not self.error

    @property
    def exposures(self) -> int:
        """Exposures used: the largest frame count over the aligned trackers."""
        return max((t.frames for t in self.trackers), default=0)


def bag_stem(bag: str | os.PathLike[str]) -> str:
    """The name the outputs of ``bag`` are called after: the bag directory's name, or the
    storage file's without ``.mcap`` / ``.db3``."""
    name = os.path.basename(os.path.abspath(os.fspath(bag)))
    for suffix in STORAGE_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[:-len(suffix)]
    return name


def bag_outputs(bag: str | os.PathLike[str], out_dir: str | os.PathLike[str], history: bool,
                attitude: bool, plot: bool) -> BagOutputs:
    """``DIR/<bag>.json`` and, if asked for, ``.history.csv``, ``.attitude.csv``, ``.png``."""
    base = os.path.join(os.path.abspath(os.fspath(out_dir)), bag_stem(bag))
    return BagOutputs(
        json=base + '.json',
        history=base + '.history.csv' if history else None,
        attitude=base + '.attitude.csv' if attitude else None,
        plot=base + '.png' if plot else None,
    )


def make_jobs(bags: Sequence[str | os.PathLike[str]], cfg: AlignmentConfig, decoder: str,
              out_dir: str | os.PathLike[str], history: bool = False, attitude: bool = False,
              plot: bool = False) -> list[BagJob]:
    """One :class:`BagJob` per bag, in order.

    Raises:
        ValueError: two bags would write the same file (same name, or the same bag twice).
    """
    jobs: list[BagJob] = []
    owner: dict[str, str] = {}
    for bag in bags:
        outputs = bag_outputs(bag, out_dir, history, attitude, plot)
        for path in outputs.paths():
            if path in owner:
                raise ValueError(f'bags {owner[path]} and {os.fspath(bag)} would both write '
                                 f'{path}: give the bags different names')
            owner[path] = os.fspath(bag)
        jobs.append(BagJob(bag=os.fspath(bag), bag_path=os.path.abspath(os.fspath(bag)),
                           cfg=cfg, decoder=decoder, outputs=outputs))
    return jobs


def process_one(job: BagJob) -> BagOutcome:
    """Process one bag and write its files; never raises for a bad bag (the outcome says).

    The same calls as the single-bag ``process`` command: :func:`process_bag`, then
    :func:`write_outputs`; only the bag's path is made absolute for opening, and the JSON
    records it as given, as the single-bag command does.
    """
    start_s = time.perf_counter()
    try:
        result = process_bag(job.bag_path, job.cfg, job.decoder)
        result.bag = job.bag
        o = job.outputs
        try:
            write_outputs(result, o.json, o.history, o.attitude, o.plot)
        except OSError as exc:
            return _failed(job, f'cannot write output: {one_line(exc)}', start_s)
    except (BagError, ProcessError) as exc:
        return _failed(job, one_line(exc), start_s)
    except Exception as exc:  # a bug must cost this bag only, not the archive run
        return _failed(job, f'internal error: {type(exc).__name__}: {one_line(exc)}', start_s)
    trackers = []
    for name in job.cfg.trackers:
        u = result.final[name]
        x, y, z = (float(v) * ARCSEC_PER_RAD for v in u.misalignment_rotvec_rad)
        trackers.append(TrackerSummary(
            tracker=name, reference=u.reference, frames=int(u.frames), theta_arcsec=(x, y, z),
            largest_semi_axis_arcsec=float(max(u.semi_axes_arcsec)),
        ))
    return BagOutcome(bag=job.bag, error='', trackers=tuple(trackers), messages=result.messages,
                      wall_s=time.perf_counter() - start_s)


def _failed(job: BagJob, error: str, start_s: float) -> BagOutcome:
    return BagOutcome(bag=job.bag, error=error, wall_s=time.perf_counter() - start_s)


Callback = Callable[[BagOutcome], None]


def run_serial(jobs: Sequence[BagJob], on_done: Callback | None = None) -> list[BagOutcome]:
    """Run the jobs here, one after the other; outcomes in job order."""
    outcomes = []
    for job in jobs:
        outcome = process_one(job)
        if on_done is not None:
            on_done(outcome)
        outcomes.append(outcome)
    return outcomes


def run_local(jobs: Sequence[BagJob], n_jobs: int, on_done: Callback | None = None,
              work: Callable[[BagJob], BagOutcome] = process_one) -> list[BagOutcome]:
    """Run the jobs on ``n_jobs`` local worker processes (:data:`START_METHOD`); outcomes in job
    order, ``on_done`` called in completion order.

    At most ``n_jobs`` bags are handed to the pool at a time, so when a worker process dies
    (killed, out of memory, a crash in a C extension) the suspects are the bags in flight: each
    is run again alone in a fresh one-worker pool -- a bag that kills that worker too fails
    with a one-line reason, the others get their normal outcome -- and the remaining bags go
    on in a new pool. ``work`` is what each worker runs on a job (a module-level function;
    tests pass one that kills its worker on some bag).
    """
    if n_jobs < 1:
        raise ValueError(f'n_jobs must be >= 1, got {n_jobs}')
    outcomes: list[BagOutcome | None] = [None] * len(jobs)

    def finish(i: int, outcome: BagOutcome) -> None:
        outcomes[i] = outcome
        if on_done is not None:
            on_done(outcome)

    todo = collections.deque(range(len(jobs)))
    while todo:
        for i in _run_pool(jobs, todo, max(1, min(n_jobs, len(todo))), finish, work):
            # the pool's workers are gone: a bag killed while writing left its temporaries
            for path in jobs[i].outputs.paths():
                remove_temporaries(path)
            if _run_pool(jobs, collections.deque([i]), 1, finish, work):
                finish(i, BagOutcome(bag=jobs[i].bag, error='the worker process died while '
                                     'processing this bag, twice (killed, out of memory or a '
                                     'crash)'))
    return [o for o in outcomes if o is not None]


def _run_pool(jobs: Sequence[BagJob], todo: collections.deque[int], workers: int,
              finish: Callable[[int, BagOutcome], None],
              work: Callable[[BagJob], BagOutcome]) -> list[int]:
    """Feed the jobs ``todo`` (taken from its left) to one pool of ``workers`` processes,
    at most ``workers`` at a time; return the jobs in flight when the pool broke ([] if it
    did not)."""
    context = multiprocessing.get_context(START_METHOD)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        in_flight: dict[concurrent.futures.Future[BagOutcome], int] = {}
        try:
            while todo or in_flight:
                while todo and len(in_flight) < workers:
                    i = todo.popleft()
                    in_flight[pool.submit(work, jobs[i])] = i
                done, _ = concurrent.futures.wait(
                    in_flight, return_when=concurrent.futures.FIRST_COMPLETED)
                broken = []
                for future in done:
                    i = in_flight.pop(future)
                    try:
                        finish(i, future.result())
                    except concurrent.futures.process.BrokenProcessPool:
                        broken.append(i)
                    except Exception as exc:  # the outcome did not come back (pickling, ...)
                        finish(i, BagOutcome(bag=jobs[i].bag, error='worker process: '
                                             f'{type(exc).__name__}: {one_line(exc)}'))
                if broken:
                    return sorted(broken + list(in_flight.values()))
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return []


def run_dask(jobs: Sequence[BagJob], address: str,
             on_done: Callback | None = None) -> list[BagOutcome]:
    """Run the jobs on the workers of the ``dask.distributed`` scheduler at ``address``;
    outcomes in job order, ``on_done`` called in completion order.

    The workers need this package installed, and must see the bags and the output directory
    at the same absolute paths (a shared file system): each worker writes its bag's files.

    Raises:
        SchedulerError: ``distributed`` is not installed, or the scheduler does not answer.
    """
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise SchedulerError(
            f'--scheduler needs dask.distributed, which is not installed ({one_line(exc)}); '
            "install the optional extra: pip install 'startracker_align[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=SCHEDULER_TIMEOUT_S,  # type: ignore[no-untyped-call]
                        set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f'cannot connect to scheduler {address}: {one_line(exc)}') from None
    outcomes: list[BagOutcome | None] = [None] * len(jobs)
    with client:
        futures = client.map(process_one, list(jobs), pure=False,
                             key=[f'process-{i}-{bag_stem(j.bag)}' for i, j in enumerate(jobs)])
        index = {f.key: i for i, f in enumerate(futures)}
        for future in as_completed(futures, loop=client.loop):  # type: ignore[no-untyped-call]
            i = index[future.key]
            try:
                outcome = future.result()
            except Exception as exc:  # KilledWorker, a worker lost, ...
                outcome = BagOutcome(bag=jobs[i].bag, error='dask task failed: '
                                     f'{type(exc).__name__}: {one_line(exc)}')
            outcomes[i] = outcome
            if on_done is not None:
                on_done(outcome)
    return [o for o in outcomes if o is not None]


SUMMARY_COLUMNS = ('bag', 'trackers', 'exposures', 'θ̂ x, y, z (arcsec)',
                   'largest semi-axis (arcsec)', 'status')


def summary_rows(outcomes: Sequence[BagOutcome]) -> list[tuple[str, ...]]:
    """Rows of :data:`SUMMARY_COLUMNS`: one per aligned tracker of a good bag, one per failed
    bag (``-`` in the number columns, ``failed: <reason>`` as status)."""
    rows: list[tuple[str, ...]] = []
    for o in outcomes:
        if not o.ok:
            rows.append((o.bag, '-', '-', '-', '-', f'failed: {o.error}'))
            continue
        for t in o.trackers:
            theta = ', '.join(f'{v:.2f}' for v in t.theta_arcsec)
            rows.append((o.bag, f'{t.tracker} vs {t.reference}', str(t.frames), f'({theta})',
                         f'{t.largest_semi_axis_arcsec:.2f}', 'ok'))
    return rows


def summary_table(outcomes: Sequence[BagOutcome]) -> str:
    """The summary as aligned text columns (the status last, unpadded), then a count line."""
    rows = [SUMMARY_COLUMNS, *summary_rows(outcomes)]
    widths = [max(len(r[c]) for r in rows) for c in range(len(SUMMARY_COLUMNS) - 1)]
    lines = ['  '.join([*(r[c].ljust(widths[c]) for c in range(len(widths))), r[-1]]).rstrip()
             for r in rows]
    failed = sum(not o.ok for o in outcomes)
    lines.append(f'{len(outcomes)} bags: {len(outcomes) - failed} processed, {failed} failed')
    return '\n'.join(lines)


def failure_line(outcome: BagOutcome) -> str:
    """The one line on stderr for a failed bag."""
    return f'startracker-align process: error: {outcome.bag}: {outcome.error}'
