"""startracker_align: misalignment estimation between spacecraft star trackers (ROS 2 Jazzy).

``startracker_align.core`` is the ROS-free estimation core (numpy + scipy);
``msg_adapters`` converts ROS messages to and from numpy with validation;
``startracker_align.nodes`` holds the thin ROS 2 nodes. See ``docs/architecture.md``.
"""

__version__ = '0.1.0'
