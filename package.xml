<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>startracker_align</name>
  <version>0.1.0</version>
  <description>
    Estimation of the small misalignment rotation between two or more spacecraft star trackers
    from the angular distances of star pairs: guaranteed (set-membership) ellipsoid observer,
    star tracker simulator, live alignment node and offline bag processing.
  </description>
  <maintainer email="startracker-align@example.org">startracker_align maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- every runtime dependency by its rosdep key -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- rosbags (bag_record, bag_replay, startracker-align simulate/process) has no rosdep key
       in the Jazzy rosdistro: install it from PyPI, `pip install rosbags` (pinned version in
       constraints.txt). The estimation core and the two nodes do not need it. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-mypy</test_depend>
  <test_depend>python3-flake8</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
