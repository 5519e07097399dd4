<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tmaml_planner</name>
  <version>0.1.0</version>
  <description>Planner node (rule-based and learned DDPG / T-DDPG / T-MAML-DDPG actors on a frame buffer) and trainer node (learning from MCAP bags) for the unprotected left turn.</description>
  <maintainer email="maintainers@tmaml-intersection.org">tmaml maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>tmaml_msgs</exec_depend>
  <exec_depend>intersection_sim</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
