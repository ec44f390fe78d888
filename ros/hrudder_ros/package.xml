<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hrudder_ros</name>
  <version>0.1.0</version>
  <description>Hopfield-RUDDER online reward redistribution: the redistributor node, a key-chest simulator, an MCAP recorder and replayer, and the live demo.</description>
  <maintainer email="hrudder@example.invalid">hrudder maintainers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>domain_coordinator</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- torch, safetensors, gymnasium and mcap come from pip (see the README, "ROS 2 package");
       the launch file needs launch and launch_ros, which a full ROS install has. -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
