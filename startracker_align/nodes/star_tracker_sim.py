"""``star_tracker_sim``: one simulated star tracker, publishing the contract's two topics.

Usage::

    ros2 run startracker_align star_tracker_sim --ros-args -r __node:=st1_sim \\
        --params-file config/st1.yaml [-p rate_hz:=20] [-p max_exposures:=100]

Parameters: :data:`~startracker_align.core.simulator.SIMULATOR_NODE_PARAMETERS`, the table of
the :class:`~startracker_align.core.simulator.TrackerSpec` fields plus ``max_exposures`` (units,
ranges: ``star_tracker_sim --help`` or ``docs/parameters.md``), all read-only. At start-up every
override goes through ``TrackerSpec.from_params``: an unknown name (other than ROS's own,
``use_sim_time``, ...) or an invalid value stops the node with one FATAL line naming it (with
the nearest known name) and exit code 2.

Exposure grid. Exposure ``k`` has the stamp ``k * period_ns`` (``period_ns = round(1e9 /
rate_hz)``) and is a pure function of the parameters and ``k``; ``k`` is taken from the node's
clock, ``k = now_ns // period_ns``, never the same ``k`` twice (missed ``k`` are skipped, as a
real tracker drops frames). Two independent processes with the same ``rate_hz`` therefore share
the grid and -- the attitude profile being a function of the stamp -- the spacecraft attitude
of every stamp. The clock is polled at four times ``rate_hz`` and exposure ``k`` is published in
the first poll after its grid time ``k * period_ns``: every process publishes ``k`` within a
quarter period (plus scheduling latency) of that instant, so independent simulators publish the
same ``k`` at nearly the same time whatever their start phase, and no stamp lies in the future.

Topics (absolute, from ``tracker_name``; the node's own name and namespace do not matter):
``/<name>/attitude`` (``geometry_msgs/msg/QuaternionStamped``, frame ``icrf``: the reported
attitude Q̂_IP) and ``/<name>/stars`` (``sensor_msgs/msg/PointCloud2`` in the contract's layout,
frame ``<name>``), with the identical ``header.stamp`` (docs/interfaces.md).

QoS: RELIABLE, KEEP_LAST depth 10, VOLATILE. A reliable publisher matches both reliable and
best-effort subscribers (the alignment node subscribes best effort, ``ros2 bag record`` and
``ros2 topic echo`` adopt reliable), so every consumer can connect; depth 10 is one second of
exposures at the default rate, enough for a reliable subscriber to ride out a short stall.
"""

from __future__ import annotations

import sys
from typing import Any

from geometry_msgs.msg import QuaternionStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from startracker_align.core.parameters import check_known, parameters_text
from startracker_align.core.simulator import (MAX_EXPOSURES, SIMULATOR_NODE_PARAMETERS,
                                              TrackerSimulator, TrackerSpec)
from msg_adapters import numpy_to_quaternion_stamped, stars_to_pointcloud2
from startracker_align.nodes._main import run_node
from startracker_align.nodes._ros_params import declare_spec, take_overrides, wants_help

NODE_NAME = 'star_tracker_sim'

#: Publisher QoS of both topics (see the module docstring).
TRACKER_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    durability=DurabilityPolicy.VOLATILE,
)

#: Clock polls per exposure period (see the module docstring).
POLLS_PER_PERIOD = 4

__all__ = ['MAX_EXPOSURES', 'StarTrackerSim', 'TRACKER_QOS', 'help_text', 'main']


def help_text() -> str:
    """``star_tracker_sim --help``: usage and the parameter table (units, ranges)."""
    return '\n'.join([
        'usage: ros2 run startracker_align star_tracker_sim --ros-args '
        '[--params-file FILE] [-p NAME:=VALUE ...]',
        '',
        'One simulated star tracker publishing /<tracker_name>/attitude and '
        '/<tracker_name>/stars.',
        'Parameters (all read-only; unknown names and invalid values stop the node, exit code '
        '2):',
        '',
        parameters_text(SIMULATOR_NODE_PARAMETERS),
        '',
        "ROS's own parameters (use_sim_time, ...) are accepted.",
    ])


class StarTrackerSim(Node):
    """Publishes exposure ``k = now // period`` of one :class:`TrackerSimulator` per grid step."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, automatically_declare_parameters_from_overrides=True,
                         **kwargs)
        # the one check, as offline: unknown names (with the nearest known), types, ranges
        overrides = take_overrides(self)
        check_known(overrides, (s.name for s in SIMULATOR_NODE_PARAMETERS))
        if not overrides.get('tracker_name'):
            raise ValueError('tracker parameter `tracker_name` is required (e.g. '
                             '--params-file config/st1.yaml or -p tracker_name:=st1)')
        self.max_exposures: int = MAX_EXPOSURES.check(
            overrides.pop(MAX_EXPOSURES.name, MAX_EXPOSURES.default))
        self.spec = TrackerSpec.from_params(overrides)
        for spec in SIMULATOR_NODE_PARAMETERS:
            declare_spec(self, spec.name, spec)
        self.simulator = TrackerSimulator(self.spec)
        self.published = 0
        self.last_k: int | None = None
        name = self.spec.tracker_name
        self._attitude_pub = self.create_publisher(QuaternionStamped, f'/{name}/attitude',
                                                   TRACKER_QOS)
        self._stars_pub = self.create_publisher(PointCloud2, f'/{name}/stars', TRACKER_QOS)
        poll_s = self.simulator.period_ns / POLLS_PER_PERIOD / 1e9
        self._timer = self.create_timer(poll_s, self._on_timer)
        self.get_logger().info(
            f'star_tracker_sim {name} ready: {self.spec.rate_hz:g} Hz '
            f'(period {self.simulator.period_ns} ns), source {self.spec.source}, '
            f'{self.spec.stars_per_frame} stars/frame, topics /{name}/attitude, /{name}/stars'
            + (f', max_exposures {self.max_exposures}' if self.max_exposures else ''))

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def due_index(self, now_ns: int) -> int | None:
        """The exposure index to publish at ``now_ns``, or ``None`` (nothing due)."""
        if now_ns <= 0:
            # ROS time 0: a simulated clock that has not started yet
            return None
        k = now_ns // self.simulator.period_ns
        if k < self.spec.start_index or (self.last_k is not None and k <= self.last_k):
            return None
        return k

    def _on_timer(self) -> None:
        k = self.due_index(self._now_ns())
        if k is None:
            return
        self.publish_exposure(k)
        if self.max_exposures and self.published >= self.max_exposures:
            self._timer.cancel()
            self.get_logger().info(
                f'published {self.published} exposures (max_exposures); idle until shutdown')

    def publish_exposure(self, k: int) -> None:
        """Simulate exposure ``k`` and publish its attitude and stars (same stamp)."""
        exposure = self.simulator.exposure(k)
        name = self.spec.tracker_name
        attitude = numpy_to_quaternion_stamped(exposure.stamp_ns, exposure.attitude_xyzw, 'icrf')
        stars = stars_to_pointcloud2(exposure.stamp_ns, name, exposure.stars)
        self._attitude_pub.publish(attitude)
        self._stars_pub.publish(stars)
        self.last_k = k
        self.published += 1


def main(args: list[str] | None = None) -> int:
    """Entry point (``_main.run_node``): spin until SIGINT/SIGTERM, destroy, shut down.

    Returns 0 on a normal shutdown, 2 when the parameters are invalid (one FATAL line).
    ``--help``: prints :func:`help_text` and returns 0 without starting ROS.
    """
    if wants_help(args):
        print(help_text())
        return 0
    return run_node(StarTrackerSim, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
