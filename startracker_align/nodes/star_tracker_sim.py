"""``star_tracker_sim``: one simulated star tracker, publishing the contract's two topics.

Usage::

    ros2 run startracker_align star_tracker_sim --ros-args -r __node:=st1_sim \\
        --params-file config/st1.yaml [-p rate_hz:=20] [-p max_exposures:=100]

Parameters: every :class:`~startracker_align.core.simulator.TrackerSpec` key (keys, units and
ranges: the table of :mod:`startracker_align.core.simulator`), read-only, validated together by
``TrackerSpec.from_params`` at start-up (a bad value stops the node with the reason), plus
``max_exposures`` (integer >= 0, 0 = unlimited: after that many exposures the node stops
publishing and idles until shut down).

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

from startracker_align.core.config import ParameterSpec
from startracker_align.core.simulator import TrackerSimulator, TrackerSpec
from msg_adapters import numpy_to_quaternion_stamped, stars_to_pointcloud2
from startracker_align.nodes._main import run_node
from startracker_align.nodes._ros_params import declare_spec, is_float_kind, read_parameter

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

#: One-line description (with unit) of each TrackerSpec key, for the parameter descriptors;
#: ranges and details are in the simulator's table. test_nodes.py checks that the keys are
#: exactly ``TrackerSpec.param_names()``.
PARAMETER_DESCRIPTIONS: dict[str, str] = {
    'tracker_name': 'tracker and frame name; topics /<name>/attitude and /<name>/stars (required)',
    'rate_hz': 'exposure rate, Hz; stamps on the grid k * round(1e9 / rate_hz) ns',
    'start_index': 'no exposure with an index k below this is published',
    'seed': 'random seed, equal for all trackers of one scenario',
    'source': 'paper: the paper\'s synthetic stars; catalog: bundled BSC5 stars',
    'mounting_xyzw': 'design orientation of the tracker in the body, x y z w',
    'true_misalignment_rotvec_arcsec': 'true mounting error, rotation vector in the body '
                                       'frame, arcsec (R_actual = Exp(phi) R_design)',
    'fov_half_angle_deg': 'half-angle of the circular field of view, deg',
    'stars_per_frame': 'paper: stars per exposure; catalog: at most this many',
    'magnitude_limit': 'faintest visual magnitude kept (catalog source), mag',
    'noise_model': 'polar_angles | isotropic | bounded_uniform',
    'noise_sigma_arcsec': '1-sigma of the star direction noise, arcsec',
    'bias_azimuth_arcsec': 'constant azimuth error (polar_angles), arcsec',
    'bias_off_axis_arcsec': 'constant off-boresight-angle error (polar_angles), arcsec',
    'noise_bound_arcsec': 'radius of the bounded_uniform error disk, arcsec',
    'attitude_error_bias_arcsec': 'constant error of the reported attitude, tracker frame, '
                                  'arcsec',
    'attitude_error_sigma_arcsec': '1-sigma of the reported attitude error per tracker axis, '
                                   'arcsec',
    'misid_rate_per_exposure': 'probability that one star of an exposure is misidentified',
    'profile': 'spacecraft attitude profile: inertial | slew | orbit',
    'profile_initial_xyzw': 'orientation of the body in icrf at t = 0, x y z w',
    'profile_axis_body': 'body-fixed rotation axis of the slew / orbit profile',
    'profile_rate_deg_s': 'slew rate about the profile axis, deg/s',
    'orbit_period_s': 'orbit period of the orbit profile, s',
    'sun_direction_icrf': 'direction of the Sun, icrf',
    'sun_exclusion_deg': 'Sun exclusion half-angle, deg (0 = off)',
}

MAX_EXPOSURES = ParameterSpec(
    'max_exposures', int, 0,
    'stop publishing after this many exposures (0 = unlimited)', 0, 2**62)


def tracker_parameter_specs() -> list[ParameterSpec]:
    """A :class:`ParameterSpec` per TrackerSpec key (defaults from ``TrackerSpec.defaults()``).

    ``tracker_name`` has no default (an empty string: required).
    """
    defaults = TrackerSpec.defaults()
    specs = []
    for name in TrackerSpec.param_names():
        default = defaults.get(name, '')
        kind = list if isinstance(default, list) else type(default)
        specs.append(ParameterSpec(name, kind, default, PARAMETER_DESCRIPTIONS[name]))
    return specs


class StarTrackerSim(Node):
    """Publishes exposure ``k = now // period`` of one :class:`TrackerSimulator` per grid step."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        specs = tracker_parameter_specs()
        for spec in specs:
            declare_spec(self, spec.name, spec, read_only=True,
                         extra_constraints='validated by TrackerSpec '
                                           '(startracker_align.core.simulator)')
        declare_spec(self, MAX_EXPOSURES.name, MAX_EXPOSURES, read_only=True)
        params = {s.name: read_parameter(self, s.name, is_float_kind(s)) for s in specs}
        if not params['tracker_name']:
            raise ValueError('tracker parameter `tracker_name` is required (e.g. '
                             '--params-file config/st1.yaml or -p tracker_name:=st1)')
        self.spec = TrackerSpec.from_params(params)
        self.simulator = TrackerSimulator(self.spec)
        self.max_exposures: int = self.get_parameter(MAX_EXPOSURES.name).value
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

    Returns 0 on a normal shutdown, 1 when the parameters are invalid (reason logged).
    """
    return run_node(StarTrackerSim, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
