#!/usr/bin/env python3
"""The multi-process tests, again and again, with every core busy (a script, not a test).

Usage (from the repository root, after ``make venv``)::

    .venv/bin/python bench/stress_integration.py                 # 20 runs, one burner per core
    .venv/bin/python bench/stress_integration.py --runs 5 --out bench_out/stress
    .venv/bin/python bench/stress_integration.py --burners 0     # the same on a quiet machine
    .venv/bin/python bench/stress_integration.py -- -k SIGINT    # extra pytest arguments

What it does: starts ``--burners`` processes of its own (default: one per core) that do
nothing but spin (``while True: pass``), so the node processes under test compete for the
cores as in a ``make test`` next to another job; then runs ``pytest`` on ``--tests`` (default
``test/test_integration.py`` and ``test/test_shutdown.py``: the simulators, the alignment
node and the bag tools as separate processes, each stopped by signals) ``--runs`` times in a
row, one fresh ``pytest`` process per run; stops the burners. Prints one line per run (passed
or not, the pytest summary line, wall time) and the pass count. With ``--out DIR`` each run's
full pytest output is kept as ``DIR/run_<i>.log``; a failed run's output is printed in any
case.

The race this is for (issue 9): under load a SIGINT that landed while rclpy converted an
incoming message made ``alignment_node`` exit 1, and the integration test failed 3 of 20 runs
with two busy loops on the two cores. ``nodes/_main.py`` now takes SIGINT/SIGTERM itself, so a
signal never raises inside rclpy; this script is how that is shown.

Exit status: 0 when every run passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import os
import signal
from pathlib import Path
import subprocess
import sys
import time

REPO = Path(__file__).resolve().parent.parent
DEFAULT_TESTS = ('test/test_integration.py', 'test/test_shutdown.py')


def start_burners(count: int) -> list[subprocess.Popen[bytes]]:
    """``count`` processes that keep one core each busy until killed."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass'],
                             stdin=subprocess.DEVNULL) for _ in range(count)]


def stop_burners(burners: Sequence[subprocess.Popen[bytes]]) -> None:
    for p in burners:
        p.kill()
    for p in burners:
        p.wait()


def summary_line(output: str) -> str:
    """pytest's last line (``N passed, M failed in T s``), or a note that there is none."""
    lines = [line.strip('= ') for line in output.strip().splitlines() if line.strip()]
    return lines[-1] if lines else '(no output)'


def run_once(tests: Sequence[str], extra: Sequence[str], env: dict[str, str]
             ) -> tuple[bool, str, float]:
    """One pytest process: (passed, its output, wall time s)."""
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           *tests, *extra], cwd=REPO, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, check=False)
    return proc.returncode == 0, proc.stdout, time.monotonic() - t0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--runs', type=int, default=20, help='pytest runs in a row (default 20)')
    p.add_argument('--burners', type=int, default=os.cpu_count() or 2,
                   help='CPU-burning processes (default: one per core)')
    p.add_argument('--tests', nargs='+', default=list(DEFAULT_TESTS), metavar='PATH',
                   help='test files or node ids (default: %(default)s)')
    p.add_argument('--out', type=Path, default=None, help='keep each run\'s output here')
    p.add_argument('pytest_args', nargs='*', help='after --: passed on to pytest')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Started in the background by a non-interactive shell, this process (and so every child)
    # would inherit SIGINT ignored; the nodes must meet SIGINT as from a terminal or launch.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONPATH'] = os.pathsep.join(
        [str(REPO), *[p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]])
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    print(f'{args.runs} runs of {" ".join(args.tests)} with {args.burners} CPU burner(s) on '
          f'{os.cpu_count()} core(s)', flush=True)
    passed = 0
    burners = start_burners(args.burners)
    try:
        for i in range(1, args.runs + 1):
            ok, output, wall_s = run_once(args.tests, args.pytest_args, env)
            passed += ok
            if args.out is not None:
                (args.out / f'run_{i:02d}.log').write_text(output, encoding='utf-8')
            print(f'run {i:2d}/{args.runs}: {"pass" if ok else "FAIL"}  '
                  f'{summary_line(output)}  ({wall_s:.0f} s)', flush=True)
            if not ok:
                print(output[-20000:], flush=True)
    finally:
        stop_burners(burners)
    print(f'passed {passed} of {args.runs} runs under load ({args.burners} burner(s))')
    return 0 if passed == args.runs else 1


if __name__ == '__main__':
    sys.exit(main())
