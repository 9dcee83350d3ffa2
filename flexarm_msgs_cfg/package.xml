<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexarm_msgs_cfg</name>
  <version>0.1.0</version>
  <description>Shared configuration (robot and scenario YAML), parameter loading and numerical kernels of the flexarm stack (standard ROS 2 messages only, no custom .msg).</description>
  <maintainer email="flexarm@example.com">flexarm maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- pip-only Python dependencies (numba, mcap, mcap-ros2-support, rosbags) are pinned in
       the repository's requirements.txt; they have no rosdep key and are not listed here. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
