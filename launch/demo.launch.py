"""The demo as a ROS 2 Jazzy launch file: two simulated trackers and the alignment node.

    ros2 launch startracker_align demo.launch.py [params_file:=/path/alignment.yaml]
        [state_file:=/path/state.json]

Parameter files come from the package's share directory (``share/startracker_align/config``):
``st1.yaml`` and ``st2.yaml`` for the simulators (the paper scenario, 10 Hz) and
``alignment.yaml`` for the alignment node unless ``params_file`` is given. The same three
processes as ``python -m startracker_align.demo``, without its monitor.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory('startracker_align'), 'config')
    params_file = LaunchConfiguration('params_file')
    state_file = LaunchConfiguration('state_file')
    sims = [
        Node(package='startracker_align', executable='star_tracker_sim', name=f'{t}_sim',
             parameters=[os.path.join(config, f'{t}.yaml')], output='screen')
        for t in ('st1', 'st2')
    ]
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=os.path.join(config, 'alignment.yaml'),
                              description='alignment_node parameter file'),
        DeclareLaunchArgument('state_file', default_value='',
                              description='alignment state file (empty: no persistence)'),
        *sims,
        Node(package='startracker_align', executable='alignment_node', name='alignment_node',
             parameters=[params_file, {'state_file': state_file}], output='screen'),
    ])
