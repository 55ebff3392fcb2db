"""``startracker-align``: offline tools (no DDS).

Subcommands::

    startracker-align simulate --duration S --out BAG [--params FILE] [--storage mcap|sqlite3]
                               [--scenario NAME|YAML | --tracker-params ST1.yaml ST2.yaml ...]
    startracker-align process BAG --params FILE --output OUT.json [--history OUT.csv]
                              [--attitude OUT.csv] [--plot OUT.png]
                              [--decoder builtin|rclpy|rosbags]
    startracker-align process BAG [BAG ...] --params FILE --output-dir DIR [--history]
                              [--attitude] [--plot] [--jobs N | --scheduler ADDRESS]
                              [--decoder builtin|rclpy|rosbags]
    startracker-align bench [...]          (forwarded to startracker_align.benchmarks)

``simulate`` writes the bag the ``star_tracker_sim`` nodes would produce, straight from the
simulator (see :func:`startracker_align.offline.simulate.write_scenario_bag`). ``process`` runs the
alignment over a bag through the same message -> engine path as ``alignment_node``
(:class:`startracker_align.feed.EngineFeed`) and writes the contract's JSON result, optionally
the per-update history, the fused attitude of every exposure (``--attitude``, the values
``alignment_node`` publishes on ``/alignment/attitude`` and ``/alignment/attitude_covariance``)
and a convergence figure. With ``--output-dir`` it processes several bags, each exactly as
the single-bag form would (the same files byte for byte), named after the bag in DIR, in
parallel on local processes (``--jobs``) or a dask.distributed cluster (``--scheduler``); a bag
that fails is reported in one line and the others go on (exit code 2 if any failed).

Bad input (missing or unreadable bag or parameter file, wrong topic types, missing topics, one
tracker only, truncated / corrupt / empty bag, unknown storage, ...) ends with one line
``startracker-align <command>: error: <problem>`` on stderr and exit code 2, and nothing is
left at the output paths: results go to temporary siblings first and are renamed into place
only when everything succeeded.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import contextlib
import os
from pathlib import Path
import shutil
import sys
import tempfile
from typing import Any

from startracker_align.core.errors import one_line

EXIT_OK = 0
EXIT_BAD_INPUT = 2


class CliError(Exception):
    """Bad input: reported as one line on stderr, exit code 2."""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f'expected a number > 0, got {text!r}')
    return value


class _Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and one line on stderr (argparse's own default code is 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f'{self.prog}: error: {" ".join(message.split())}\n')


def build_parser() -> argparse.ArgumentParser:
    """The ``startracker-align`` command line."""
    p = _Parser(prog='startracker-align', description=__doc__.split('\n')[0])
    sub = p.add_subparsers(dest='command', required=True, parser_class=_Parser)

    s = sub.add_parser('simulate', help='write a simulated scenario bag (no DDS)')
    s.add_argument('--params', type=Path, default=None,
                   help='alignment parameter YAML; its trackers must be in the scenario')
    s.add_argument('--duration', type=_positive_float, required=True, metavar='S',
                   help='simulated time span, s')
    s.add_argument('--out', type=Path, required=True, metavar='BAG', help='bag to create')
    s.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    src = s.add_mutually_exclusive_group()
    src.add_argument('--scenario', default='paper', metavar='NAME|YAML',
                     help='scenario name (a file of startracker_align/core/data/scenarios) or '
                          'a YAML file (default: paper)')
    src.add_argument('--tracker-params', type=Path, nargs='+', default=None, metavar='YAML',
                     help='star_tracker_sim parameter files, one tracker each')

    r = sub.add_parser(
        'process', help='estimate the misalignment from one bag or many',
        description='One bag: process BAG --output OUT.json [--history OUT.csv] [--attitude '
                    'OUT.csv] [--plot OUT.png]. Many bags: process BAG [BAG ...] --output-dir '
                    'DIR [--history] [--attitude] [--plot] [--jobs N | --scheduler ADDRESS]; '
                    'each bag gives the files of the one-bag form, byte for byte, named after '
                    'the bag (its directory name, or its .mcap/.db3 file name without the '
                    'suffix): DIR/<bag>.json, DIR/<bag>.history.csv, DIR/<bag>.attitude.csv, '
                    'DIR/<bag>.png. A bag that fails is reported in one line on stderr and the '
                    'others go on; a summary table follows on stdout; exit code 0 if all bags '
                    'succeeded, 2 otherwise.')
    r.add_argument('bag', type=Path, nargs='+', metavar='BAG')
    r.add_argument('--params', type=Path, required=True, help='alignment parameter YAML')
    where = r.add_mutually_exclusive_group()
    where.add_argument('--output', type=Path, default=None, metavar='OUT.json',
                       help='result of the one BAG')
    where.add_argument('--output-dir', type=Path, default=None, metavar='DIR',
                       help='results of every BAG, DIR/<bag>.json (DIR is created if missing)')
    r.add_argument('--history', type=Path, nargs='?', const=True, default=None, metavar='OUT.csv',
                   help='per-exposure θ̂ (rad) and ellipsoid semi-axes (arcsec); with '
                        '--output-dir no file name: DIR/<bag>.history.csv')
    r.add_argument('--attitude', type=Path, nargs='?', const=True, default=None,
                   metavar='OUT.csv',
                   help='fused attitude of the reference per exposure: q (x y z w, icrf) and '
                        'its covariance (upper triangle, rad²); needs fused_attitude: true; '
                        'with --output-dir no file name: DIR/<bag>.attitude.csv')
    r.add_argument('--plot', type=Path, nargs='?', const=True, default=None, metavar='OUT.png',
                   help='convergence figure; with --output-dir no file name: DIR/<bag>.png')
    run = r.add_mutually_exclusive_group()
    run.add_argument('--jobs', type=_positive_int, default=1, metavar='N',
                     help='with --output-dir: bags processed at once, each in a local worker '
                          'process (default 1: one after the other in this process)')
    run.add_argument('--scheduler', default=None, metavar='ADDRESS',
                     help='with --output-dir: run the bags on the dask.distributed scheduler '
                          'at ADDRESS (e.g. tcp://host:8786; needs the optional extra: pip '
                          'install .[cluster]); its workers must see the bags and DIR at the '
                          'same absolute paths')
    r.add_argument('--decoder', choices=('builtin', 'rclpy', 'rosbags'), default='builtin',
                   help="CDR decoder: builtin (default; this package's reader of the tracker "
                        'messages, rclpy for anything else), rclpy, or the pure-Python rosbags '
                        'typestore; all give the same estimate')

    sub.add_parser('bench', help='benchmarks (see startracker-align bench --help)',
                   add_help=False)
    return p


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _load_config(path: Path) -> Any:
    from startracker_align.core.config import AlignmentConfig

    if not path.is_file():
        raise CliError(f'parameter file not found: {path}')
    try:
        return AlignmentConfig.from_yaml(path)
    except (ValueError, KeyError, TypeError, OSError) as exc:
        raise CliError(f'parameter file {path}: {one_line(exc)}') from None


def _load_scenario(args: argparse.Namespace) -> Any:
    from startracker_align.core import simulator

    try:
        if args.tracker_params:
            params: list[dict[str, Any]] = []
            for path in args.tracker_params:
                if not path.is_file():
                    raise CliError(f'tracker parameter file not found: {path}')
                params.extend(simulator.tracker_params_from_ros_yaml(path))
            return simulator.scenario_from_tracker_params(params, name='tracker-params')
        return simulator.load_scenario(args.scenario)
    except CliError:
        raise
    except (ValueError, KeyError, TypeError, OSError) as exc:
        raise CliError(f'scenario: {one_line(exc)}') from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected an integer, got {text!r}') from None
    if value < 1:
        raise argparse.ArgumentTypeError(f'expected an integer >= 1, got {text!r}')
    return value


def _progress_bar(total: int, unit: str) -> Any:
    """A tqdm bar on stderr, disabled when stderr is not a terminal."""
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, disable=not sys.stderr.isatty(), file=sys.stderr,
                leave=False, dynamic_ncols=True)


def _advance(bar: Any, done: int, total: int | None = None) -> None:
    """Move a tqdm bar to ``done`` (of ``total``, if given)."""
    if total is not None:
        bar.total = total
    bar.update(done - bar.n)


def _check_output_dir(path: Path, what: str) -> None:
    parent = path.resolve().parent
    if not parent.is_dir():
        raise CliError(f'{what} directory does not exist: {parent}')


# --------------------------------------------------------------------------------------------
# simulate
# --------------------------------------------------------------------------------------------


def cmd_simulate(args: argparse.Namespace) -> int:
    """``simulate``: scenario -> bag (written next to ``--out`` and renamed when complete)."""
    from startracker_align.bags import BagError
    from startracker_align.offline.simulate import write_scenario_bag

    scenario = _load_scenario(args)
    if args.params is not None:
        cfg = _load_config(args.params)
        absent = [t for t in cfg.all_trackers if t not in scenario.tracker_names]
        if absent:
            raise CliError(
                f'trackers {", ".join(absent)} of {args.params} are not in scenario '
                f'{scenario.name!r} ({", ".join(scenario.tracker_names)})'
            )
    out: Path = args.out
    if out.exists():
        raise CliError(f'output bag exists already: {out}')
    _check_output_dir(out, 'output')
    n = max(1, -(-int(round(args.duration * 1e9)) // int(scenario.period_ns)))
    staging = Path(
        tempfile.mkdtemp(prefix=f'.{out.name}.', suffix='.tmp', dir=out.resolve().parent)
    )
    try:
        with _progress_bar(n, 'exposure') as bar:
            counts = write_scenario_bag(
                scenario, args.duration, staging / out.name, args.storage,
                progress=lambda done: _advance(bar, done),
            )
        os.replace(staging / out.name, out)
    except BagError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f'cannot write {out}: {one_line(exc)}') from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    total = sum(counts.values())
    print(f'wrote {out}: {total} messages, {n} exposures of {", ".join(scenario.tracker_names)} '
          f'({args.storage})')
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# process
# --------------------------------------------------------------------------------------------


def cmd_process(args: argparse.Namespace) -> int:
    """``process``: one bag (``--output``) or many (``--output-dir``)."""
    if args.output_dir is not None:
        return _process_many(args)
    if args.output is None:
        raise CliError('--output OUT.json (one bag) or --output-dir DIR (one or more bags) is '
                       'required')
    if len(args.bag) != 1:
        raise CliError(f'--output takes one bag, got {len(args.bag)}: use --output-dir DIR for '
                       'several')
    if args.jobs != 1 or args.scheduler is not None:
        raise CliError('--jobs and --scheduler need --output-dir')
    for option in ('history', 'attitude', 'plot'):
        if getattr(args, option) is True:
            raise CliError(f'--{option} needs a file name with --output')
    return _process_one(args, args.bag[0])


def _process_one(args: argparse.Namespace, bag: Path) -> int:
    """``process BAG --output OUT.json ...``: bag -> JSON (+ CSV history, + PNG plot), all
    renamed into place at the end."""
    from startracker_align.bags import BagError
    from startracker_align.offline.process import (
        ProcessError,
        process_bag,
        result_json,
        write_outputs,
    )

    cfg = _load_config(args.params)
    optional = (args.history, args.attitude, args.plot)
    outputs: list[Path] = [args.output] + [p for p in optional if p is not None]
    if len({p.resolve() for p in outputs}) != len(outputs):
        raise CliError('--output, --history, --attitude and --plot must be different files')
    if args.attitude is not None and not cfg.fused_attitude:
        raise CliError(f'--attitude needs fused_attitude: true (it is false in {args.params})')
    for path in outputs:
        _check_output_dir(path, 'output')
        if path.is_dir():
            raise CliError(f'output path is a directory: {path}')
    try:
        with _progress_bar(0, 'msg') as bar:
            result = process_bag(bag, cfg, args.decoder,
                                 progress=lambda done, total: _advance(bar, done, total))
    except (BagError, ProcessError) as exc:
        raise CliError(str(exc)) from None

    try:
        write_outputs(result, args.output, args.history, args.attitude, args.plot)
    except OSError as exc:
        raise CliError(f'cannot write output: {one_line(exc)}') from None
    from startracker_align.core.rotations import ARCSEC_PER_RAD

    for name, entry in result_json(result)['trackers'].items():
        theta = ', '.join(f'{v * ARCSEC_PER_RAD:.2f}' for v in entry['misalignment_rotvec_rad'])
        print(f'{name} vs {entry["reference"]}: θ̂ = ({theta}) arcsec after '
              f'{entry["frames"]} exposures, {entry["pairs_used"]} pairs')
    return EXIT_OK


def _process_many(args: argparse.Namespace) -> int:
    """``process BAG [BAG ...] --output-dir DIR ...``: every bag on its own (serially, on
    local worker processes or on a dask cluster), one progress bar, a summary table; exit 2 if
    any bag failed."""
    from startracker_align.offline import many

    if args.output is not None:
        raise CliError('--output and --output-dir exclude each other')
    for option in ('history', 'attitude', 'plot'):
        value = getattr(args, option)
        if value is not None and value is not True:
            raise CliError(f'--{option} takes no file name with --output-dir (got {value}): '
                           f'the files are named after the bags in the directory')
    cfg = _load_config(args.params)
    if args.attitude is not None and not cfg.fused_attitude:
        raise CliError(f'--attitude needs fused_attitude: true (it is false in {args.params})')
    out_dir: Path = args.output_dir
    if out_dir.exists() and not out_dir.is_dir():
        raise CliError(f'output directory is not a directory: {out_dir}')
    _check_output_dir(out_dir, 'output')
    try:
        jobs = many.make_jobs(args.bag, cfg, args.decoder, out_dir, history=bool(args.history),
                              attitude=bool(args.attitude), plot=bool(args.plot))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    for job in jobs:
        for path in job.outputs.paths():
            if Path(path).is_dir():
                raise CliError(f'output path is a directory: {path}')
    created = not out_dir.exists()
    try:
        out_dir.mkdir(exist_ok=True)
    except OSError as exc:
        raise CliError(f'cannot create output directory {out_dir}: {one_line(exc)}') from None

    with _progress_bar(len(jobs), 'bag') as bar:
        def on_done(outcome: many.BagOutcome) -> None:
            if not outcome.ok:
                bar.write(many.failure_line(outcome), file=sys.stderr)
            bar.update(1)

        try:
            if args.scheduler is not None:
                outcomes = many.run_dask(jobs, args.scheduler, on_done)
            elif args.jobs == 1:
                outcomes = many.run_serial(jobs, on_done)
            else:
                outcomes = many.run_local(jobs, args.jobs, on_done)
        except many.SchedulerError as exc:
            if created:  # leave nothing behind when no bag could start
                with contextlib.suppress(OSError):
                    out_dir.rmdir()
            raise CliError(str(exc)) from None
    print(many.summary_table(outcomes))
    return EXIT_OK if all(o.ok for o in outcomes) else EXIT_BAD_INPUT


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``startracker-align``; returns the exit code (0 ok, 2 bad input, or any bag of
    ``process --output-dir`` failed)."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list and args_list[0] == 'bench':
        from startracker_align.benchmarks import accuracy as bench

        return int(bench.main(args_list[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(args_list)
    command = {'simulate': cmd_simulate, 'process': cmd_process}[args.command]
    try:
        return command(args)
    except CliError as exc:
        print(f'startracker-align {args.command}: error: {one_line(exc)}', file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == '__main__':
    sys.exit(main())
