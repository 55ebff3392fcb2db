#!/usr/bin/env python3
"""Cost of the alignment node's per-update outputs: rclpy message + ``publish(msg)`` vs the
serialized twin + ``publish(bytes)`` (a script, not a test).

Usage (from the repository root)::

    .venv/bin/python bench/cdr_writers.py [--repeats 7] [--number 2000]

One node, one publisher per message type (RELIABLE, depth 10), no subscribers, on the domain of
``ROS_DOMAIN_ID`` with local discovery. For every output kind the same inputs go through four
calls: the rclpy builder alone, the builder and ``publish(msg)``, the CDR twin alone, the twin and
``publish(bytes)``; µs per call, the minimum over ``--repeats`` runs of ``--number`` calls each.
The last table: the two validators that were rewritten, against the numpy formulation they
replaced (copied in ``test/test_cdr_writers.py``).
"""

from __future__ import annotations

import argparse
import os
import sys
import timeit
from typing import Any, Callable

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

import rclpy  # noqa: E402
from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from msg_adapters import (attitude_covariance_cdr, ellipsoid_cdr, feasible_set_cdr,  # noqa: E402
                          numpy_to_attitude_covariance, numpy_to_ellipsoid,
                          numpy_to_feasible_set, numpy_to_quaternion_stamped,
                          quaternion_stamped_cdr)
from msg_adapters._common import check_unit_quat  # noqa: E402
from msg_adapters.ellipsoid import _validate_matrix  # noqa: E402


def _us(fn: Callable[[], Any], number: int, repeats: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeats)) / number * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=7)
    parser.add_argument('--number', type=int, default=2000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a = rng.normal(size=(3, 3)) * 1e-5
    p = a @ a.T + 1e-12 * np.eye(3)
    stamp_ns, frame = 1_765_000_000_123_456_789, 'st1'
    rclpy.init()
    node = rclpy.create_node('bench_cdr_writers')
    try:
        pubs = {t: node.create_publisher(t, f'/bench_cdr/{t.__name__.lower()}', 10)
                for t in (QuaternionStamped, Float64MultiArray, PointCloud2)}
        cases: list[tuple[str, Any, Callable[[], Any], Callable[[], bytes]]] = [
            ('QuaternionStamped', QuaternionStamped,
             lambda: numpy_to_quaternion_stamped(stamp_ns, q, frame),
             lambda: quaternion_stamped_cdr(stamp_ns, q, frame)),
            ('ellipsoid (Float64MultiArray)', Float64MultiArray,
             lambda: numpy_to_ellipsoid(p), lambda: ellipsoid_cdr(p)),
            ('attitude_covariance (F64MultiArray)', Float64MultiArray,
             lambda: numpy_to_attitude_covariance(p), lambda: attitude_covariance_cdr(p)),
        ]
        for n in (0, 40, 200):
            v = rng.normal(size=(n, 3)) * 1e-5
            cases.append((f'feasible_set (PointCloud2, N={n})', PointCloud2,
                          lambda v=v: numpy_to_feasible_set(stamp_ns, frame, v),
                          lambda v=v: feasible_set_cdr(stamp_ns, frame, v)))
        print(f'µs per call, min of {args.repeats} x {args.number}; no subscribers\n')
        print(f'| {"output":36s} | build msg | + publish(msg) | cdr bytes | + publish(bytes) |')
        print(f'|{"-" * 38}|-----------|----------------|-----------|------------------|')
        for label, msg_type, build, cdr in cases:
            pub = pubs[msg_type]
            t = [_us(build, args.number, args.repeats),
                 _us(lambda: pub.publish(build()), args.number, args.repeats),
                 _us(cdr, args.number, args.repeats),
                 _us(lambda: pub.publish(cdr()), args.number, args.repeats)]
            print(f'| {label:36s} | {t[0]:9.1f} | {t[1]:14.1f} | {t[2]:9.1f} | {t[3]:16.1f} |')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'test'))
    from test_cdr_writers import _check_unit_quat_numpy, _validate_matrix_numpy
    print(f'\n| {"validator":36s} | numpy form | now |')
    print(f'|{"-" * 38}|------------|-----|')
    for label, old, new in [
        ('_validate_matrix (SPD 3x3)', lambda: _validate_matrix_numpy(p, 'p', 1e-9),
         lambda: _validate_matrix(p, 'p', 1e-9)),
        ('check_unit_quat', lambda: _check_unit_quat_numpy(q, 'q', 1e-6),
         lambda: check_unit_quat(q, 'q', 1e-6)),
    ]:
        print(f'| {label:36s} | {_us(old, args.number, args.repeats):10.1f} | '
              f'{_us(new, args.number, args.repeats):3.1f} |')


if __name__ == '__main__':
    main()
