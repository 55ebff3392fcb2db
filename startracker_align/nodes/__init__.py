"""ROS 2 nodes of startracker_align: thin shells that convert, validate, schedule and publish.

``star_tracker_sim`` and ``alignment_node`` (live), ``bag_record`` and ``bag_replay`` (bags).
The estimation itself lives in :mod:`startracker_align.core`.
"""
