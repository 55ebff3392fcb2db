#!/usr/bin/env python3
"""Exit codes of the four executables for each signal case, as a table (a script, not a test).

Usage (from the repository root, after ``make venv``)::

    .venv/bin/python bench/shutdown_codes.py                 # each case 3 times
    .venv/bin/python bench/shutdown_codes.py --repeat 10 --domain 42

For ``star_tracker_sim``, ``alignment_node`` (fed by two simulators, state file on),
``bag_record`` (recording a simulator) and ``bag_replay`` (playing a 60 s bag), each started as
``ros2 run`` starts it (:func:`startracker_align.demo.node_command`), busy for
``--busy-s`` seconds after its ready line (:data:`READY`: a signal before ``run_node`` has
installed its handlers, while Python still imports the modules, meets Python's defaults), then
sent: SIGINT; SIGTERM; SIGINT and a second SIGINT 20 ms later (as
under ``ros2 launch``); for ``alignment_node`` also 25 SIGINTs 2 ms apart while it saves its
state after every update. Prints one row per executable and case: the exit codes seen (with
how often) and how many runs printed a ``Traceback``. ``test/test_shutdown.py`` asserts the
same cases; this prints what a user sees, for the record (e.g. issue 9's closing note).
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Sequence
import os
from pathlib import Path
import random
import signal
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from startracker_align.bags import BagWriter, serialize  # noqa: E402
from startracker_align.demo import (NodeProcess, child_environment, start_node,  # noqa: E402
                                    stop_nodes)

CONFIG = REPO / 'config'
CASES: dict[str, tuple[tuple[signal.Signals, ...], float]] = {
    'SIGINT': ((signal.SIGINT,), 0.0),
    'SIGTERM': ((signal.SIGTERM,), 0.0),
    'SIGINT + SIGINT 20 ms later': ((signal.SIGINT, signal.SIGINT), 0.02),
    '25 SIGINTs 2 ms apart, saving every update': ((signal.SIGINT,) * 25, 0.002),
}
EXECUTABLES = ('star_tracker_sim', 'alignment_node', 'bag_record', 'bag_replay')
#: The log line after which an executable runs (its signal handlers installed), and how long
#: to wait for it (start-up under load); the signals come ``--busy-s`` after it.
READY = {'star_tracker_sim': ' ready: ', 'alignment_node': 'alignment_node ready',
         'bag_record': 'recording to ', 'bag_replay': ' -> '}
READY_TIMEOUT_S = 30.0


def _sim(tracker: str, env: dict[str, str], logs: Path) -> NodeProcess:
    return start_node(f'{tracker}_sim', 'star_tracker_sim',
                      ['-r', f'__node:={tracker}_sim', '--params-file',
                       str(CONFIG / f'{tracker}.yaml'), '-p', 'rate_hz:=20.0'], env, logs)


def _replay_bag(path: Path) -> Path:
    from msg_adapters import numpy_to_quaternion_stamped
    import numpy as np

    t0_ns = 1_700_000_000 * 10**9
    with BagWriter(path) as writer:
        writer.add_topic('/st1/attitude', 'geometry_msgs/msg/QuaternionStamped')
        for k in range(600):
            stamp_ns = t0_ns + k * 100_000_000
            msg = numpy_to_quaternion_stamped(stamp_ns, np.array([0.0, 0.0, 0.0, 1.0]), 'icrf')
            writer.write('/st1/attitude', serialize(msg), stamp_ns)
    return path


def one_run(executable: str, case: str, env: dict[str, str], work: Path, busy_s: float
            ) -> tuple[int, bool]:
    """Start, wait ``busy_s``, send the case's signals; (exit code, traceback printed)."""
    logs = work / 'logs'
    helpers: list[NodeProcess] = []
    signals, gap_s = CASES[case]
    try:
        if executable == 'star_tracker_sim':
            target = _sim('st1', env, logs)
        elif executable == 'alignment_node':
            helpers = [_sim('st1', env, logs), _sim('st2', env, logs)]
            period = '0.0' if len(signals) > 2 else '1.0'
            target = start_node('alignment_node', 'alignment_node',
                                ['--params-file', str(CONFIG / 'alignment.yaml'),
                                 '-p', f"state_file:={work / 'state.json'}",
                                 '-p', f'state_save_period_s:={period}'], env, logs)
        elif executable == 'bag_record':
            helpers = [_sim('st1', env, logs)]
            target = start_node('bag_record', 'bag_record', [], env, logs,
                                args=['-o', str(work / 'recorded'), '/st1/attitude',
                                      '/st1/stars'])
        else:
            target = start_node('bag_replay', 'bag_replay', [], env, logs,
                                args=[str(_replay_bag(work / 'to_replay'))])
        deadline = time.monotonic() + READY_TIMEOUT_S
        while READY[executable] not in target.log_text() and time.monotonic() < deadline \
                and target.process.poll() is None:
            time.sleep(0.1)
        time.sleep(busy_s)
        for k, sig in enumerate(signals):
            if k:
                time.sleep(gap_s)
            if target.process.poll() is None:
                target.process.send_signal(sig)
        code = stop_nodes([target], timeout_s=20.0)[target.label]
        return code, 'Traceback' in target.log_text()
    finally:
        stop_nodes(helpers)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--repeat', type=int, default=3, help='runs per case (default 3)')
    p.add_argument('--busy-s', type=float, default=2.0,
                   help='time from the ready line to the first signal (default 2 s)')
    p.add_argument('--executables', nargs='+', default=list(EXECUTABLES), choices=EXECUTABLES)
    p.add_argument('--domain', type=int, default=None, help='ROS_DOMAIN_ID (default random)')
    args = p.parse_args(argv)
    # Started in the background by a non-interactive shell, this process (and so every child)
    # would inherit SIGINT ignored; the nodes must meet SIGINT as from a terminal or launch.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    domain = args.domain if args.domain is not None else random.randint(101, 232)
    env = child_environment(domain, dict(os.environ))
    print(f'ROS_DOMAIN_ID={domain}, {args.repeat} run(s) per case, first signal '
          f'{args.busy_s:g} s after the ready line', file=sys.stderr)
    print('| executable | case | exit codes (runs) | runs with a traceback |')
    print('|---|---|---|---|')
    for executable in args.executables:
        for case in CASES:
            if case.startswith('25 SIGINTs') and executable != 'alignment_node':
                continue
            codes: Counter[int] = Counter()
            tracebacks = 0
            for _ in range(args.repeat):
                with tempfile.TemporaryDirectory(prefix='shutdown_codes-') as tmp:
                    code, traceback = one_run(executable, case, env, Path(tmp), args.busy_s)
                codes[code] += 1
                tracebacks += traceback
            seen = ', '.join(f'{c} ({n})' for c, n in sorted(codes.items()))
            print(f'| `{executable}` | {case} | {seen} | {tracebacks} of {args.repeat} |',
                  flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
