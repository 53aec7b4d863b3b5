<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>opted_control</name>
  <version>0.1.0</version>
  <description>Plan-tracking control: the MPC that turns waypoint plans into commands, the vehicle models it predicts with, closed-loop tracking, its benchmark and the controller node.</description>
  <maintainer email="opted-ros@example.com">OPTED-ROS developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>opted_interfaces</exec_depend>
  <exec_depend>opted_common</exec_depend>
  <exec_depend>opted_sim</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-casadi</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
