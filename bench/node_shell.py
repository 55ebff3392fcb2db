#!/usr/bin/env python3
"""The live node's own work per exposure, without the middleware (a script, not a test).

Usage (from the repository root, after ``make venv``)::

    .venv/bin/python bench/node_shell.py                    # 300 exposures, paper scenario
    .venv/bin/python bench/node_shell.py --tree /tmp/v010   # another checkout's node, same run
    .venv/bin/python bench/node_shell.py --profile 30       # + cProfile top 30 (cumulative)

Builds ``alignment_node`` in this process (``config/alignment.yaml``) and calls its subscription
callbacks directly, in a hot loop, with the messages the trackers would send (the shipped
``config/st1.yaml``/``st2.yaml`` simulated, attitude then stars, tracker by tracker): what the
callbacks receive from rclpy -- the serialized bytes for a subscription made with ``raw=True``,
else the message as rclpy's take gives it (deserialized from its bytes). Everything the node
does with a message is counted (decoding and validation, the engine, building and publishing
the outputs -- its publishers have no subscriber, so ``publish`` hands the bytes to Fast DDS and
returns); the middleware's delivery, rclpy's take and the executor's wake-ups are not. Those are
what ``bench/latency.py`` adds on top (node CPU per exposure there = this + them).

Prints µs per exposure (wall and thread CPU, best of ``--repeat`` runs, each on a fresh node).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import time
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--tree', type=Path, default=REPO,
                    help='checkout whose node to run (default: this one)')
    ap.add_argument('--exposures', type=int, default=300)
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--profile', type=int, default=0, metavar='N',
                    help='also print a cProfile of one run (top N by cumulative time)')
    args = ap.parse_args(argv)
    tree = args.tree.resolve()
    sys.path.insert(0, str(tree))
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        os.environ['AMENT_PREFIX_PATH'] = os.pathsep.join([sys.prefix, *prefixes])
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message
    import yaml

    from msg_adapters import numpy_to_quaternion_stamped, stars_to_pointcloud2
    from startracker_align.core.simulator import TrackerSimulator
    from startracker_align.demo import scenario_from_files
    from startracker_align.nodes.alignment_node import AlignmentNode

    config = tree / 'config'
    names = ('st1', 'st2')
    scenario = scenario_from_files([config / f'{t}.yaml' for t in names])
    sims = {t: TrackerSimulator(scenario, t) for t in names}
    wire: list[tuple[str, str, bytes]] = []
    for k in range(args.exposures):
        for t in names:
            e = sims[t].exposure(k)
            wire.append(('attitude', t, serialize_message(
                numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf'))))
            wire.append(('stars', t, serialize_message(
                stars_to_pointcloud2(e.stamp_ns, t, e.stars))))
    doc = yaml.safe_load((config / 'alignment.yaml').read_text(encoding='utf-8'))
    params = doc['alignment_node']['ros__parameters']
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    rclpy.init()

    def calls(node: Any) -> list[tuple[Any, Any]]:
        subs = {s.topic_name: s for s in node.subscriptions}
        out = []
        for kind, t, raw in wire:
            sub = subs[f'/{t}/{kind}']
            out.append((sub.callback, raw if sub.raw else deserialize_message(raw, sub.msg_type)))
        return out

    def run() -> tuple[float, float, Any]:
        node = AlignmentNode(parameter_overrides=overrides)
        todo = calls(node)
        w0, c0 = time.perf_counter(), time.thread_time()
        for callback, msg in todo:
            callback(msg)
        w1, c1 = time.perf_counter(), time.thread_time()
        return w1 - w0, c1 - c0, node

    best_w = best_c = float('inf')
    for _ in range(args.repeat):
        w, c, node = run()
        published = {t: s.published for t, s in node._pairs.items()}
        node.destroy_node()
        best_w, best_c = min(best_w, w), min(best_c, c)
    n = args.exposures
    print('| node tree | exposures | updates published | µs per exposure, wall | CPU |')
    print('|---|---|---|---|---|')
    print(f'| {tree} | {n} | {published} | {1e6 * best_w / n:.0f} | {1e6 * best_c / n:.0f} |')
    if args.profile:
        import cProfile
        import pstats
        node = AlignmentNode(parameter_overrides=overrides)
        todo = calls(node)
        prof = cProfile.Profile()
        prof.enable()
        for callback, msg in todo:
            callback(msg)
        prof.disable()
        pstats.Stats(prof).sort_stats('cumulative').print_stats(args.profile)
    rclpy.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
