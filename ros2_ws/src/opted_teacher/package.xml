<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>opted_teacher</name>
  <version>0.1.0</version>
  <description>Privileged driving teacher: attention policy, PPO training and the Lambda labelling function.</description>
  <maintainer email="opted-ros@example.com">OPTED-ROS developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>opted_interfaces</exec_depend>
  <exec_depend>opted_common</exec_depend>
  <exec_depend>opted_sim</exec_depend>
  <exec_depend>opted_control</exec_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
