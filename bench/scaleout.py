"""Scale-out re-processing: ``startracker-align process BAG ... --output-dir DIR --jobs N``.

Simulates ``--bags`` bags of the paper scenario (``--duration`` s each, seeds 1, 2, ...), then
times the real command (a subprocess, interpreter start and pool start included) over all of
them with each ``--jobs`` value, and optionally on a dask ``LocalCluster`` (``--dask``, worker
counts; needs the optional extra ``cluster``). Prints one table: wall s, bags/s, exposures/s and
the speed-up against the first row (1 job). Every run's files are compared byte for byte with
those of the first run. Nothing is asserted; the machine's core count and load are printed with
the table, since a shared machine changes the numbers::

    .venv/bin/python bench/scaleout.py                        # 20 bags x 30 s, jobs 1, 2, 4
    .venv/bin/python bench/scaleout.py --bags 8 --duration 10 --jobs 1,2 --dask 2
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time

REPO_ROOT = Path(__file__).resolve().parent.parent
PARAMS = REPO_ROOT / 'config' / 'alignment.yaml'
if str(REPO_ROOT) not in sys.path:  # this work tree's package, as the subprocesses use
    sys.path.insert(0, str(REPO_ROOT))


def _counts(text: str) -> list[int]:
    values = [int(v) for v in text.split(',') if v]
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f'expected positive integers like 1,2,4, got {text!r}')
    return values


def make_bags(work: Path, n_bags: int, duration_s: float) -> list[Path]:
    """``n_bags`` paper-scenario bags (seed i + 1 for bag i), written in-process."""
    from startracker_align.core.simulator import load_scenario
    from startracker_align.offline.simulate import write_scenario_bag

    bags = []
    for i in range(n_bags):
        bag = work / 'bags' / f'paper_seed{i + 1:03d}'
        write_scenario_bag(load_scenario('paper', {'seed': i + 1}), duration_s, bag, 'mcap')
        bags.append(bag)
    return bags


def run_process(bags: list[Path], out: Path, option: list[str]) -> float:
    """Wall time, s, of one ``process --output-dir`` run over ``bags`` (history written too)."""
    cmd = [sys.executable, '-m', 'startracker_align.cli', 'process', *map(str, bags),
           '--params', str(PARAMS), '--output-dir', str(out), '--history', *option]
    start_s = time.perf_counter()
    res = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
    wall_s = time.perf_counter() - start_s
    if res.returncode != 0:
        raise SystemExit(f'process failed ({res.returncode}):\n{res.stdout}\n{res.stderr}')
    return wall_s


def exposures_in(out: Path) -> int:
    """Exposures used over all bags: the largest ``frames`` of each result JSON."""
    total = 0
    for path in sorted(out.glob('*.json')):
        trackers = json.loads(path.read_text())['trackers']
        total += max(int(t['frames']) for t in trackers.values())
    return total


def cpu_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine so far (``/proc/stat``, all cores)."""
    with open('/proc/stat', encoding='ascii') as f:
        values = [int(v) for v in f.readline().split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    return sum(values) - idle, sum(values)


def same_files(a: Path, b: Path) -> bool:
    names = sorted(p.name for p in a.iterdir())
    return names == sorted(p.name for p in b.iterdir()) and all(
        (a / n).read_bytes() == (b / n).read_bytes() for n in names)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--bags', type=int, default=20, help='number of bags (default 20)')
    p.add_argument('--duration', type=float, default=30.0, help='s per bag (default 30)')
    p.add_argument('--jobs', type=_counts, default=[1, 2, 4], help='--jobs values (1,2,4)')
    p.add_argument('--dask', type=_counts, default=[],
                   help='LocalCluster worker counts to run with --scheduler (default none)')
    p.add_argument('--work', type=Path, default=None, help='work directory (default: temp)')
    args = p.parse_args(argv)

    work = args.work or Path(tempfile.mkdtemp(prefix='scaleout-'))
    work.mkdir(parents=True, exist_ok=True)
    try:
        start_s = time.perf_counter()
        bags = make_bags(work, args.bags, args.duration)
        print(f'{len(bags)} bags of {args.duration:g} s (paper scenario, 10 Hz) written in '
              f'{time.perf_counter() - start_s:.1f} s')
        runs: list[tuple[str, list[str]]] = [(f'--jobs {n}', ['--jobs', str(n)])
                                             for n in args.jobs]
        rows = []
        first: Path | None = None
        for label, option in runs + [(f'dask {n} workers', ['dask', str(n)])
                                     for n in args.dask]:
            out = work / f'out_{len(rows)}'
            load_before = os.getloadavg()[0]
            busy0, total0 = cpu_jiffies()
            if option[0] == 'dask':
                from distributed import LocalCluster

                with LocalCluster(processes=True, n_workers=int(option[1]),
                                  threads_per_worker=1, host='127.0.0.1', scheduler_port=0,
                                  dashboard_address=None, silence_logs=40) as cluster:
                    wall_s = run_process(bags, out, ['--scheduler', cluster.scheduler_address])
            else:
                wall_s = run_process(bags, out, option)
            busy1, total1 = cpu_jiffies()
            busy = (busy1 - busy0) / max(1, total1 - total0)
            exposures = exposures_in(out)
            first = first or out
            rows.append((label, wall_s, exposures, same_files(first, out), load_before, busy))
        base_s = rows[0][1]
        print(f'\nmachine: {os.cpu_count()} cores, shared (load average before each run, and '
              'how busy all cores were during it, whoever used them)\n')
        print('| run | wall s | bags/s | exposures/s | speed-up vs first | files = first run '
              '| load avg | machine busy |')
        print('|---|---|---|---|---|---|---|---|')
        for label, wall_s, exposures, same, load, busy in rows:
            print(f'| {label} | {wall_s:.1f} | {len(bags) / wall_s:.2f} | '
                  f'{exposures / wall_s:.0f} | {base_s / wall_s:.2f}× | '
                  f'{"yes" if same else "NO"} | {load:.1f} | {100 * busy:.0f} % |')
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
