#!/usr/bin/env python3
"""Latency and load of the live ``alignment_node`` on loopback (a script, not a test).

Usage (from the repository root, after ``make venv``)::

    .venv/bin/python bench/latency.py                      # 10 Hz x 2 and 100 Hz x 3, 10 s each
    .venv/bin/python bench/latency.py --duration 30 --cases 10x2,50x3,100x3
    .venv/bin/python bench/latency.py --profile bench_out/latency   # + cProfile of the node
    .venv/bin/python bench/latency.py --cases 10x2 --subscribe all  # + markers, feasible set...
    git archive 5b30178 | tar -x -C /tmp/v010
    .venv/bin/python bench/latency.py --cases 10x2 --node-tree /tmp/v010   # release 0.1.0's node

For every case ``<rate>x<trackers>`` it starts ``alignment_node`` as its own process (the shipped
``config/alignment.yaml`` for two trackers, ``config/alignment_3trackers.yaml`` for three) on a
free ROS domain with local discovery, and this script plays the trackers itself: it simulates
the exposures beforehand (``TrackerSimulator.exposure(k)`` of the shipped ``config/st*.yaml``
with ``rate_hz`` overridden, converted by the msg_adapters), and publishes exposure ``k`` of every
tracker at its grid time ``k * period`` (attitude then stars, tracker by tracker, with the
simulator's QoS), so the publish time of every message is known. The node's outputs come back to
this script.

Latency of an update of pair ``<ref>-<name>`` for the exposure of stamp ``k * period``: from
the publish of the last message the update needs (``/<name>/stars`` of that exposure: the
trackers are published in order, the reference first) to the *reception* of the last of the
update's three outputs (``relative_attitude``, ``misalignment``, ``ellipsoid``; paired by
publication sequence number). Publish times are ``time.time_ns()`` taken right before
``publish()``; reception times are the middleware's ``received_timestamp`` of the message info
(same system clock, taken by the DDS reader thread: independent of when this script's executor
gets round to the callback). "to node publish" is the same up to the node's ``source_timestamp``
of the last output (without the return trip).

First exposure after start: the latency of exposure ``k0`` (the first one published, for every
pair: the largest), against one exposure period -- a compile or warm-up pause of the node on its
first message shows here; "warm-up max" is the largest latency over the warm-up exposures.

Dropped exposures: exposures published (per pair) minus updates received for them. CPU: the
alignment node's ``utime + stime`` from ``/proc/<pid>/stat`` over the measured window (after the
warm-up), in % of one core; the script's own CPU over the same window is printed too (it runs
on the same machine and competes for the same cores).

"node CPU per exposure" is that CPU divided by the exposure instants published in the window
(one instant = one exposure of every tracker). ``--subscribe all`` also subscribes to the
untimed outputs (``feasible_set``, ``markers``, the fused attitude and its covariance), as a
viewer or a recorder would: the node builds the markers only while someone subscribes.

Prints a markdown table (also written to ``<out>/latency.md`` with ``--out``). Targets (reported,
never asserted): p99 < 5 ms at 10 Hz with two trackers; no exposure dropped at 100 Hz with three.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
import math
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import time
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# ament_index (message type support, our share/ lookups) finds packages through
# AMENT_PREFIX_PATH: the interpreter's prefix (the venv) holds the ROS wheels' share/
_prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
if sys.prefix not in _prefixes:
    os.environ['AMENT_PREFIX_PATH'] = os.pathsep.join([sys.prefix, *_prefixes])

CONFIG = REPO / 'config'
#: Domain ids to choose from (Fast DDS port arithmetic allows ids up to 232).
DOMAIN_IDS = range(101, 233)
#: Alignment parameter file per number of trackers.
PARAMS = {2: CONFIG / 'alignment.yaml', 3: CONFIG / 'alignment_3trackers.yaml'}
#: ``--subscribe`` choices; the untimed outputs of 'all', per aligned tracker and fused.
SUBSCRIBE_SETS = ('timed', 'all')
#: ``--node`` choices: the alignment node, or its middleware floor (bench/floor_node.py).
NODES = ('alignment', 'floor', 'floor-takes')
UNTIMED_OUTPUTS = ('feasible_set', 'markers')


@dataclass(frozen=True)
class Case:
    rate_hz: float
    trackers: int

    @property
    def label(self) -> str:
        return f'{self.rate_hz:g} Hz x {self.trackers}'


@dataclass
class Output:
    """The outputs of one update received so far: kind -> (received ns, source ns)."""

    stamp_ns: int | None = None
    times: dict[str, tuple[int, int]] = field(default_factory=dict)


@dataclass
class CaseResult:
    case: Case
    published: dict[str, int]
    received: dict[str, int]
    latency_ms: list[float]
    to_node_ms: list[float]
    node_cpu_percent: float
    #: node CPU (utime + stime) over the window per exposure instant (all trackers), ms
    node_cpu_ms_per_exposure: float
    script_cpu_percent: float
    node_drops: dict[str, str]
    window_s: float
    #: latency of the first exposure after start (every pair's), ms; None if not received
    first_ms: float | None = None
    #: largest latency over the warm-up exposures (the first ``--warmup`` seconds), ms
    warmup_max_ms: float | None = None
    #: "to node publish" of the first exposure after start, ms
    first_to_node_ms: float | None = None
    #: messages received of the untimed outputs (``--subscribe all``), per topic
    untimed_received: dict[str, int] = field(default_factory=dict)


def parse_cases(text: str) -> list[Case]:
    cases = []
    for part in text.split(','):
        try:
            rate, n = part.lower().split('x')
            case = Case(float(rate), int(n))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f'expected cases like 10x2,100x3 (<rate_hz>x<trackers>), got {part!r}') from None
        if case.trackers not in PARAMS or not 0 < case.rate_hz <= 1000:
            raise argparse.ArgumentTypeError(
                f'{part!r}: trackers must be one of {sorted(PARAMS)} and rate in (0, 1000] Hz')
        cases.append(case)
    return cases


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--cases', type=parse_cases, default=parse_cases('10x2,100x3'),
                   help='comma-separated <rate_hz>x<trackers> (trackers 2 or 3); '
                        'default 10x2,100x3')
    p.add_argument('--duration', type=float, default=10.0,
                   help='seconds of exposures published per case (after the warm-up)')
    p.add_argument('--warmup', type=float, default=1.0,
                   help='seconds of exposures first published and not measured')
    p.add_argument('--out', type=Path, default=None,
                   help='directory for latency.md, the node logs and profiles')
    p.add_argument('--node-nice', type=int, default=None, metavar='N',
                   help='run the node with this nice value (negative values need root): on a '
                        'shared machine, shows what the node does when it gets a core')
    p.add_argument('--domain-id', type=int, default=None, metavar='N',
                   help='ROS domain to use (default: a free one of 101..232, probed)')
    p.add_argument('--profile', type=Path, default=None, metavar='DIR',
                   help='run the node under cProfile, write DIR/<case>.prof and print the top '
                        'functions')
    p.add_argument('--subscribe', choices=SUBSCRIBE_SETS, default='timed',
                   help="outputs this script subscribes to: 'timed' (relative_attitude, "
                        "misalignment, ellipsoid: the three timed), 'all' (also feasible_set, "
                        'markers, the fused attitude and its covariance, as RViz or a recorder '
                        'would; received, not timed); default timed')
    p.add_argument('--node', choices=NODES, default='alignment',
                   help="the process measured: 'alignment' (alignment_node) or 'floor' "
                        '(bench/floor_node.py: the same subscriptions, publishers, executor and '
                        'publishes per exposure with no decoding or estimation -- what the '
                        "middleware alone costs here), 'floor-takes' (the floor node publishing "
                        'nothing: its takes, wake-ups and timer; CPU only); default alignment')
    p.add_argument('--node-tree', type=Path, default=None, metavar='DIR',
                   help='run the alignment node of another source tree (e.g. release 0.1.0 '
                        'unpacked by `git archive 5b30178`): `python -m '
                        'startracker_align.nodes.alignment_node` of this interpreter with '
                        'PYTHONPATH = DIR and DIR/config parameter files; the same bench '
                        'otherwise (the CPU baseline, side by side)')
    return p


# -- processes and ROS ------------------------------------------------------------------------

def proc_cpu_s(pid: int) -> float:
    """utime + stime of process ``pid`` (all its threads), s."""
    text = Path(f'/proc/{pid}/stat').read_text()
    fields = text[text.rindex(')') + 2:].split()
    # fields[0] is field 3 (state); utime, stime are fields 14, 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def start_alignment_node(case: Case, env: dict[str, str], log_path: Path,
                         profile_path: Path | None, nice: int | None = None,
                         node_tree: Path | None = None, floor: str | None = None
                         ) -> subprocess.Popen:
    params = PARAMS[case.trackers]
    if node_tree is not None:
        params = node_tree / 'config' / params.name
        env = dict(env, PYTHONPATH=os.pathsep.join(
            [str(node_tree), *(p for p in env.get('PYTHONPATH', '').split(os.pathsep)
                               if p and Path(p).resolve() != REPO)]))
    ros_args = ['--ros-args', '--params-file', str(params), '-p', 'diagnostics_period_s:=1.0']
    if floor is not None:
        profiled = [] if profile_path is None else ['-m', 'cProfile', '-o', str(profile_path)]
        silent = ['--no-publish'] if floor == 'floor-takes' else []
        command = [sys.executable, *profiled, str(REPO / 'bench' / 'floor_node.py'),
                   '--params', str(params), *silent, *ros_args]
    elif node_tree is not None and profile_path is None:
        command = [sys.executable, '-m', 'startracker_align.nodes.alignment_node', *ros_args]
    elif profile_path is None:
        from startracker_align.demo import node_command
        command = [*node_command('alignment_node'), *ros_args]
    else:
        command = [sys.executable, '-m', 'cProfile', '-o', str(profile_path),
                   '-m', 'startracker_align.nodes.alignment_node', *ros_args]
    if nice is not None:
        command = ['nice', '-n', str(nice), *command]  # nice execs: the pid stays the node's
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, 'wb')  # noqa: SIM115 - the child owns it
    # cwd: `python -m` puts the working directory first on sys.path, so a node tree must be it
    return subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL,
                            cwd=None if node_tree is None else node_tree)


def stop(process: subprocess.Popen, timeout_s: float = 15.0) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def open_free_domain(domain_id: int | None = None) -> tuple[int, Any]:
    """A context on ``domain_id``, or on a domain where no other participant shows up within
    0.5 s."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is not None:
        context = Context()
        rclpy.init(context=context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        return domain_id, context
    for domain_id in random.sample(list(DOMAIN_IDS), 8):
        context = Context()
        rclpy.init(context=context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        probe = Node('latency_probe', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(probe)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        others = [n for n in probe.get_node_names() if n != probe.get_name()]
        executor.shutdown()
        probe.destroy_node()
        if not others:
            return domain_id, context
        context.try_shutdown()
    raise RuntimeError('no free ROS domain found')


# -- one case ---------------------------------------------------------------------------------

def run_case(case: Case, duration_s: float, warmup_s: float, out: Path | None,
             profile_dir: Path | None, nice: int | None = None,
             domain: int | None = None, subscribe: str = 'timed',
             node_tree: Path | None = None, floor: str | None = None) -> CaseResult:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import QuaternionStamped
    from visualization_msgs.msg import MarkerArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64MultiArray

    from startracker_align.core.config import AlignmentConfig
    from startracker_align.core.simulator import (TrackerSimulator,
                                                  scenario_from_tracker_params,
                                                  tracker_params_from_ros_yaml)
    from startracker_align.demo import child_environment
    from msg_adapters import (diagnostic_array_to_dicts,
                              numpy_to_quaternion_stamped,
                              stars_to_pointcloud2)
    from startracker_align.nodes.star_tracker_sim import TRACKER_QOS

    cfg = AlignmentConfig.from_yaml(PARAMS[case.trackers])
    names = list(cfg.all_trackers)
    scenario = scenario_from_tracker_params(
        [tracker_params_from_ros_yaml(CONFIG / f'{t}.yaml')[0] | {'rate_hz': case.rate_hz}
         for t in names])
    period_ns = scenario.period_ns
    sims = {t: TrackerSimulator(scenario, t) for t in names}

    domain_id, context = open_free_domain(domain)
    node = Node('latency_bench', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    pubs = {t: (node.create_publisher(QuaternionStamped, f'/{t}/attitude', TRACKER_QOS),
                node.create_publisher(PointCloud2, f'/{t}/stars', TRACKER_QOS)) for t in names}
    outputs: dict[str, dict[int, Output]] = {t: {} for t in cfg.trackers}
    diagnostics: list[list[dict[str, Any]]] = []

    def on_output(name: str, kind: str, msg: Any, info: dict) -> None:
        rec = outputs[name].setdefault(info['publication_sequence_number'], Output())
        rec.times[kind] = (info['received_timestamp'], info['source_timestamp'])
        if kind == 'misalignment':
            rec.stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    for name in cfg.trackers:
        for topic, msg_type in (('relative_attitude', QuaternionStamped),
                                ('misalignment', QuaternionStamped),
                                ('ellipsoid', Float64MultiArray)):
            node.create_subscription(msg_type, f'/alignment/{name}/{topic}',
                                     partial(on_output, name, topic), qos)
    untimed: dict[str, int] = {}

    def on_untimed(topic: str, msg: Any) -> None:
        untimed[topic] = untimed.get(topic, 0) + 1

    if subscribe == 'all':
        topics_types = [(f'/alignment/{n}/{k}', t) for n in cfg.trackers
                        for k, t in zip(UNTIMED_OUTPUTS, (PointCloud2, MarkerArray))]
        topics_types += [('/alignment/attitude', QuaternionStamped),
                         ('/alignment/attitude_covariance', Float64MultiArray)]
        for topic, msg_type in topics_types:
            node.create_subscription(msg_type, topic, partial(on_untimed, topic), qos)
    node.create_subscription(DiagnosticArray, '/diagnostics',
                             lambda m: diagnostics.append(diagnostic_array_to_dicts(m)), 50)

    tag = f'{case.rate_hz:g}hz_{case.trackers}trackers'
    log_dir = out if out is not None else Path('/tmp')
    profile_path = None if profile_dir is None else profile_dir / f'{tag}.prof'
    if profile_path is not None:
        profile_path.parent.mkdir(parents=True, exist_ok=True)
    env = child_environment(domain_id)
    process = start_alignment_node(case, env, log_dir / f'alignment_node_{tag}.log',
                                   profile_path, nice, node_tree, floor)
    try:
        deadline = time.monotonic() + 60.0
        topics = [f'/alignment/{n}/{k}' for n in cfg.trackers
                  for k in ('relative_attitude', 'misalignment', 'ellipsoid')]
        while not (all(p.get_subscription_count() > 0 for pair in pubs.values() for p in pair)
                   and all(node.count_publishers(t) > 0 for t in topics)):
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f'alignment_node did not come up (exit {process.poll()})')
            executor.spin_once(timeout_sec=0.05)
        executor.spin_once(timeout_sec=0.5)

        n_warm = int(round(warmup_s * case.rate_hz))
        n_total = n_warm + int(round(duration_s * case.rate_hz))
        # simulate every exposure beforehand, starting far enough ahead on the grid
        t_sim = time.perf_counter()
        for t in names:
            sims[t].exposure(0)
        per_exposure_s = time.perf_counter() - t_sim
        lead_s = 1.0 + 1.5 * per_exposure_s * n_total
        k0 = (time.time_ns() + int(lead_s * 1e9)) // period_ns + 1
        messages = []
        for k in range(k0, k0 + n_total):
            row = []
            for t in names:
                e = sims[t].exposure(k)
                row.append((t, numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf'),
                            stars_to_pointcloud2(e.stamp_ns, t, e.stars)))
            messages.append(row)

        publish_ns: dict[tuple[str, int], int] = {}
        sys.setswitchinterval(0.0005)
        cpu0 = wall0 = script0 = None
        for i, row in enumerate(messages):
            k = k0 + i
            due_ns = k * period_ns
            while True:
                wait_ns = due_ns - time.time_ns()
                if wait_ns <= 0:
                    break
                executor.spin_once(timeout_sec=min(wait_ns * 1e-9, 0.002))
            if i == n_warm:
                cpu0, wall0 = proc_cpu_s(process.pid), time.monotonic()
                script0 = time.process_time()
            for t, attitude, stars in row:
                pubs[t][0].publish(attitude)
                publish_ns[(t, k * period_ns)] = time.time_ns()
                pubs[t][1].publish(stars)
        assert cpu0 is not None and wall0 is not None and script0 is not None
        cpu1, wall1, script1 = proc_cpu_s(process.pid), time.monotonic(), time.process_time()
        window_s = wall1 - wall0

        # the last outputs and a diagnostics report that has seen them
        expected = {n: n_total for n in cfg.trackers}
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
            done = {n: sum(1 for o in outputs[n].values() if len(o.times) == 3)
                    for n in cfg.trackers}
            if done == expected and time.monotonic() > wall1 + 1.2:
                break
    finally:
        code = stop(process)
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
    if code != 0:
        print(f'warning: alignment_node exited with {code}', file=sys.stderr)

    stamps_measured = {k * period_ns for k in range(k0 + n_warm, k0 + n_total)}
    stamps_all = {k * period_ns for k in range(k0, k0 + n_total)}
    latency, to_node = [], []
    first: list[float] = []
    first_to_node: list[float] = []
    warm: list[float] = []
    received = {}
    for name in cfg.trackers:
        got = 0
        for rec in outputs[name].values():
            if len(rec.times) != 3 or rec.stamp_ns not in stamps_all:
                continue
            got += 1
            if rec.stamp_ns not in stamps_measured:
                sent = publish_ns[(name, rec.stamp_ns)]
                warm.append((max(r for r, _ in rec.times.values()) - sent) * 1e-6)
                if rec.stamp_ns == k0 * period_ns:
                    first.append(warm[-1])
                    first_to_node.append((max(s for _, s in rec.times.values()) - sent) * 1e-6)
                continue
            sent = publish_ns[(name, rec.stamp_ns)]
            latency.append((max(r for r, _ in rec.times.values()) - sent) * 1e-6)
            to_node.append((max(s for _, s in rec.times.values()) - sent) * 1e-6)
        received[name] = got
    node_drops = {}
    if diagnostics:
        for status in diagnostics[-1]:
            v = status['values']
            node_drops[status['name']] = ', '.join(
                f'{k} {v[k]}' for k in sorted(v)
                if k.startswith(('drops.', 'reference_drops.'))) or 'none'
    return CaseResult(case, {n: n_total for n in cfg.trackers}, received, latency, to_node,
                      100.0 * (cpu1 - cpu0) / window_s,
                      1e3 * (cpu1 - cpu0) / max(n_total - n_warm, 1),
                      100.0 * (script1 - script0) / window_s,
                      node_drops, window_s, max(first) if len(first) == len(cfg.trackers)
                      else None, max(warm, default=None),
                      max(first_to_node) if len(first_to_node) == len(cfg.trackers) else None,
                      untimed)


def percentile(values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (``q`` in %); NaN for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = max(1, math.ceil(q / 100.0 * len(ordered)))
    return ordered[rank - 1]


def _ms(value: float | None) -> str:
    return '–' if value is None else f'{value:.2f}'


def table(results: Sequence[CaseResult]) -> str:
    head = ('| case | exposures published per pair | updates received (per pair) | dropped | '
            'latency p50 / p99 / max, ms | to node publish p50 / p99, ms | '
            'node CPU, % of one core | node CPU per exposure, ms | script CPU, % | '
            'first exposure, ms (period) | first exposure to node publish, ms | '
            'warm-up max, ms |')
    lines = [head, '|' + '---|' * 12]
    for r in results:
        published = sum(r.published.values())
        received = sum(r.received.values())
        per_pair = ', '.join(f'{n} {c}' for n, c in r.received.items())
        lat = r.latency_ms
        lines.append(
            f'| {r.case.label} | {next(iter(r.published.values()))} | {per_pair} | '
            f'{published - received} | {percentile(lat, 50):.2f} / {percentile(lat, 99):.2f} / '
            f'{max(lat, default=math.nan):.2f} | {percentile(r.to_node_ms, 50):.2f} / '
            f'{percentile(r.to_node_ms, 99):.2f} | {r.node_cpu_percent:.1f} | '
            f'{r.node_cpu_ms_per_exposure:.3f} | '
            f'{r.script_cpu_percent:.1f} | {_ms(r.first_ms)} ({1e3 / r.case.rate_hz:g}'
            f"{'' if r.first_ms is None or r.first_ms <= 1e3 / r.case.rate_hz else ': LONGER'}"
            f') | {_ms(r.first_to_node_ms)} | {_ms(r.warmup_max_ms)} |')
    return '\n'.join(lines)


#: Where the node's time goes: (label, file name suffix, function name), cumulative times.
PROFILE_PARTS: tuple[tuple[str, str, str], ...] = (
    ('executor: spin_once (all)', 'rclpy/executors.py', 'spin_once'),
    ('executor: wait (idle, or waiting for a CPU)', '~',
     '<built-in method rclpy._rclpy_pybind11.wait>'),
    ('executor: take_message', 'rclpy/executors.py', '_take_subscription'),
    ('callbacks: /<name>/stars', 'alignment_node.py', '_on_stars'),
    ('  EngineFeed.stars (decode + engine)', 'startracker_align/feed.py', 'stars'),
    ('    pointcloud2_to_stars (decode, validate)', 'star_cloud.py', 'pointcloud2_to_stars'),
    ('    PairAligner.update (estimator)', 'core/engine.py', 'update'),
    ('  publishing the three outputs', 'alignment_node.py', '_publish_update'),
    ('    rclpy Publisher.publish', 'rclpy/publisher.py', 'publish'),
    ('callbacks: /<name>/attitude', 'alignment_node.py', '_on_attitude'),
    ('diagnostics timer', 'alignment_node.py', '_on_diagnostics_timer'),
)


def print_profile(path: Path, top: int = 20) -> None:
    """Breakdown of the node's profile by :data:`PROFILE_PARTS`, then the top functions."""
    import pstats

    if not path.is_file():
        print(f'(no profile written to {path})')
        return
    stats = pstats.Stats(str(path))
    print(f'\ncProfile of alignment_node ({path}); total {stats.total_tt:.2f} s '
          '(profiler overhead included: Python code runs ~2x slower under cProfile)')
    print('| part | calls | cumulative s |\n|---|---|---|')
    for label, suffix, name in PROFILE_PARTS:
        calls, cum = 0, 0.0
        for (file, _, func), (_, nc, _, ct, _) in stats.stats.items():  # type: ignore
            if func == name and file.endswith(suffix):
                calls, cum = calls + nc, cum + ct
        print(f'| {label} | {calls} | {cum:.3f} |')
    print(f'\ntop {top} by own time:')
    stats.sort_stats('tottime').print_stats(top)


def main(argv: Sequence[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    if not (ns.duration > 0 and ns.warmup >= 0):
        build_parser().error('--duration must be > 0 and --warmup >= 0')
    results = []
    for case in ns.cases:
        print(f'{case.label}: {ns.warmup:g} s warm-up + {ns.duration:g} s ...', flush=True)
        r = run_case(case, ns.duration, ns.warmup, ns.out, ns.profile, ns.node_nice,
                     ns.domain_id, ns.subscribe, ns.node_tree,
                     None if ns.node == 'alignment' else ns.node)
        results.append(r)
        print(f'  node drop counters: {r.node_drops or "(no diagnostics received)"}')
        if r.untimed_received:
            print(f'  untimed outputs received: {r.untimed_received}')
        if ns.profile is not None:
            print_profile(ns.profile / f'{case.rate_hz:g}hz_{case.trackers}trackers.prof')
    text = table(results)
    print()
    print(text)
    print(f'\n{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} (1 min) at the end')
    if ns.out is not None:
        ns.out.mkdir(parents=True, exist_ok=True)
        (ns.out / 'latency.md').write_text(text + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
