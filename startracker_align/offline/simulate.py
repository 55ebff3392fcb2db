"""``startracker-align simulate``: a simulated scenario written as a rosbag2 bag, no DDS."""

from __future__ import annotations

from collections.abc import Callable
import os
from typing import Any

from startracker_align.bags import ATTITUDE_MSGTYPE, STARS_MSGTYPE
from startracker_align.feed import ATTITUDE_FRAME_ID


def write_scenario_bag(
    scenario: Any,
    duration_s: float,
    out: str | os.PathLike[str],
    storage: str = 'mcap',
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Write the messages the ``star_tracker_sim`` nodes would publish for ``scenario``.

    For each exposure index ``k`` (from each tracker's ``start_index``; exposures whose stamp
    lies within ``duration_s`` of the first) and each tracker in scenario order, the
    ``/<name>/attitude`` and then the ``/<name>/stars`` message, built by the msg_adapters from
    ``TrackerSimulator(scenario, name).exposure(k)`` and serialized by rclpy; log time = stamp.
    Publisher QoS recorded: RELIABLE, VOLATILE, KEEP_LAST 10.

    Args:
        scenario: a :class:`startracker_align.core.simulator.Scenario`.
        duration_s: simulated time span, s (> 0); at least one exposure is written.
        out: bag directory to create (must not exist).
        storage: ``"mcap"`` or ``"sqlite3"``.
        progress: called with the number of exposure indices done, after each.

    Returns:
        ``{topic: message count}``.

    Raises:
        ValueError: non-positive duration. BagError: the bag cannot be written.
    """
    from rclpy.qos import QoSProfile

    from startracker_align.bags import BagWriter, serialize
    from startracker_align.core.simulator import TrackerSimulator
    from msg_adapters import (
        numpy_to_quaternion_stamped,
        stars_to_pointcloud2,
    )

    if not duration_s > 0:
        raise ValueError(f'duration_s must be > 0, got {duration_s!r}')
    sims = [TrackerSimulator(scenario, name) for name in scenario.tracker_names]
    period_ns = int(scenario.period_ns)
    k_first = min(int(s.spec.start_index) for s in sims)
    n = max(1, -(-int(round(duration_s * 1e9)) // period_ns))  # ceil(duration / period)
    qos = [QoSProfile(depth=10)]
    with BagWriter(out, storage) as writer:  # type: ignore[arg-type]
        for sim in sims:
            writer.add_topic(f'/{sim.name}/attitude', ATTITUDE_MSGTYPE, qos)
            writer.add_topic(f'/{sim.name}/stars', STARS_MSGTYPE, qos)
        for i, k in enumerate(range(k_first, k_first + n)):
            for sim in sims:
                if k < sim.spec.start_index:
                    continue
                exp = sim.exposure(k)
                att = numpy_to_quaternion_stamped(exp.stamp_ns, exp.attitude_xyzw,
                                                  ATTITUDE_FRAME_ID)
                cloud = stars_to_pointcloud2(exp.stamp_ns, sim.name, exp.stars)
                writer.write(f'/{sim.name}/attitude', serialize(att), exp.stamp_ns)
                writer.write(f'/{sim.name}/stars', serialize(cloud), exp.stamp_ns)
            if progress is not None:
                progress(i + 1)
        return writer.topic_message_counts
