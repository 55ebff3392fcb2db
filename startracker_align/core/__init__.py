"""ROS-free estimation core of startracker_align (numpy + scipy only)."""
