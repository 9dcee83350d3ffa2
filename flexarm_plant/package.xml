<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexarm_plant</name>
  <version>0.1.0</version>
  <description>Simulated plant of the flexible two-link arm (rclpy node publishing joint states, clock and diagnostics).</description>
  <maintainer email="flexarm@example.com">flexarm maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Dependencies = what the package's modules import (tests/system/test_packaging.py checks
       it). Python libraries by their rosdep keys; "pip-only" lists the imports that have no
       rosdep key (installed from requirements.txt, where every version is pinned). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>flexarm_msgs_cfg</exec_depend>
  <!-- sensor mode: the driver runs the estimator's ROS-free EKF core on its own readings
       (driver_estimate.py); the controller never imports the plant -->
  <exec_depend>flexarm_controller</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <!-- pip-only: -->

  <test_depend>python3-pytest</test_depend>
  <!-- the plant's tests check the integrator against scipy's solve_ivp -->
  <test_depend>python3-scipy</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
