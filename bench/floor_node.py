#!/usr/bin/env python3
"""The middleware floor of ``alignment_node``: its I/O without its work (a benchmark, not a node).

Usage (normally started by ``bench/latency.py --node floor``)::

    .venv/bin/python bench/floor_node.py --params config/alignment.yaml

What it is: the alignment node's topology on this rclpy and Fast DDS, with nothing in between.
The same subscriptions (``/<name>/attitude`` and ``/<name>/stars`` of every tracker of the
parameter file, raw, ``INPUT_QOS``), the same publishers (the five outputs of every aligned
tracker, ``/alignment/attitude`` and its covariance, ``OUTPUT_QOS``; ``/diagnostics``), the same
executor and spin loop (``run_node(..., events_executor=True)``), the same one-second
diagnostics timer. Per message it reads only the header stamp out of the CDR bytes. When the
reference's and a tracker's attitude and stars of one stamp have arrived, it publishes that
pair's four outputs the node publishes when nobody subscribes to the markers (relative
attitude, misalignment, ellipsoid, feasible set; prepared CDR bytes of the usual sizes --
a 106-vertex feasible set, the median of the paper scenario -- with the stamp written in);
when every tracker's exposure has arrived, the fused attitude and its covariance. No
decoding, no validation, no estimate. ``--no-publish``: the same without any publish (the
takes, wake-ups and timer alone; ``bench/latency.py --node floor-takes``: CPU only, there are no
outputs to time).

Why: the CPU and the latency this process costs per exposure are what any rclpy node with the
contract's inputs and outputs pays on this machine before doing any work (the executor's
wake-ups, the takes, the publishes): the lower bound of ``alignment_node``'s numbers measured
by the same bench, side by side. It is not part of the package and is never installed.
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
import struct
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from msg_adapters import (attitude_covariance_cdr, ellipsoid_cdr, feasible_set_cdr,  # noqa: E402
                          quaternion_stamped_cdr)
from startracker_align.core.config import AlignmentConfig  # noqa: E402
from startracker_align.nodes._main import run_node  # noqa: E402
from startracker_align.nodes.alignment_node import (  # noqa: E402
    ATTITUDE_OUTPUTS, INPUT_QOS, OUTPUT_QOS, PAIR_OUTPUTS)

#: (sec, nanosec) right after the 4-byte encapsulation header of a message starting with a
#: std_msgs/Header (both tracker types and the stamped outputs).
STAMP = struct.Struct('<iI')
STAMP_OFFSET = 4
#: Vertices of the prepared feasible set (the paper scenario's median, bench/README.md).
FEASIBLE_SET_VERTICES = 106


def _stamped(template: bytes, stamp_ns: int) -> bytes:
    """``template`` with its header stamp replaced by ``stamp_ns``."""
    out = bytearray(template)
    STAMP.pack_into(out, STAMP_OFFSET, *divmod(stamp_ns, 1_000_000_000))
    return bytes(out)


class FloorNode(Node):
    """The alignment node's subscriptions, publishers and timer; publishes prepared bytes."""

    def __init__(self, params_file: Path, publish: bool = True) -> None:
        super().__init__('alignment_node')
        #: False: take every message and track the stamps, publish nothing (the takes' share)
        self.publish = publish
        cfg = AlignmentConfig.from_yaml(params_file)
        self.reference = cfg.reference_tracker
        self.trackers = list(cfg.trackers)
        self.all_trackers = list(cfg.all_trackers)
        rng = np.random.default_rng(0)
        vertices_rad = rng.uniform(-1e-5, 1e-5, (FEASIBLE_SET_VERTICES, 3))
        identity = np.array([0.0, 0.0, 0.0, 1.0])
        p_rad2 = np.diag([1e-10, 2e-10, 3e-10])
        self.templates = (
            quaternion_stamped_cdr(0, identity, self.reference),
            quaternion_stamped_cdr(0, identity, self.reference),
            ellipsoid_cdr(p_rad2),
            feasible_set_cdr(0, self.reference, vertices_rad))
        self.attitude_templates = (quaternion_stamped_cdr(0, identity, 'icrf'),
                                   attitude_covariance_cdr(p_rad2))
        # the node's own output list: the same topics, types and QoS in the same order
        self.outputs = {
            name: [self.create_publisher(msg_type, f'/alignment/{name}/{topic}', OUTPUT_QOS)
                   for topic, msg_type in PAIR_OUTPUTS]
            for name in self.trackers}
        self.attitude_outputs = [self.create_publisher(msg_type, topic, OUTPUT_QOS)
                                 for topic, msg_type in ATTITUDE_OUTPUTS]
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        #: stamp -> {(tracker, kind)} arrived
        self.arrived: dict[int, set[tuple[str, str]]] = {}
        self.exposures = 0
        for name in self.all_trackers:
            self.create_subscription(QuaternionStamped, f'/{name}/attitude',
                                     partial(self.on_message, name, 'attitude'), INPUT_QOS,
                                     raw=True)
            self.create_subscription(PointCloud2, f'/{name}/stars',
                                     partial(self.on_message, name, 'stars'), INPUT_QOS,
                                     raw=True)
        self.create_timer(1.0, self.on_diagnostics)
        self.get_logger().info(f'floor node: {self.all_trackers}, reference {self.reference}')

    def complete(self, got: set[tuple[str, str]], name: str) -> bool:
        return (name, 'attitude') in got and (name, 'stars') in got

    def on_message(self, name: str, kind: str, raw: bytes) -> None:
        sec, nanosec = STAMP.unpack_from(raw, STAMP_OFFSET)
        stamp_ns = sec * 1_000_000_000 + nanosec
        got = self.arrived.setdefault(stamp_ns, set())
        before = {t for t in self.all_trackers if self.complete(got, t)}
        got.add((name, kind))
        now = {t for t in self.all_trackers if self.complete(got, t)}
        if now == before or self.reference not in now or not self.publish:
            if len(now) == len(self.all_trackers):
                self.arrived.pop(stamp_ns, None)
            return
        for tracker in self.trackers:
            if tracker in now and (tracker not in before or self.reference not in before):
                for pub, template in zip(self.outputs[tracker], self.templates):
                    pub.publish(_stamped(template, stamp_ns) if pub.msg_type is not
                                Float64MultiArray else template)
        if len(now) == len(self.all_trackers):
            self.exposures += 1
            pubs = self.attitude_outputs
            pubs[0].publish(_stamped(self.attitude_templates[0], stamp_ns))
            pubs[1].publish(self.attitude_templates[1])
            for old in [s for s in self.arrived if s <= stamp_ns]:
                del self.arrived[old]

    def on_diagnostics(self) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [DiagnosticStatus(name=f'{self.reference}-{t}', message='floor node')
                      for t in self.trackers]
        self.diagnostics_pub.publish(msg)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    split = args.index('--ros-args') if '--ros-args' in args else len(args)
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--params', type=Path, required=True,
                   help='the alignment node parameter file (trackers and reference)')
    p.add_argument('--no-publish', action='store_true',
                   help='take and track every message but publish nothing: the share of the '
                        'takes, wake-ups and timer in the floor')
    ns = p.parse_args(args[:split])
    return run_node(lambda: FloorNode(ns.params, not ns.no_publish), 'alignment_node',
                    [sys.argv[0], *args[split:]], events_executor=True)


if __name__ == '__main__':
    sys.exit(main())
