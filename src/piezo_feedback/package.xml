<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_feedback</name>
  <version>0.1.0</version>
  <description>Notch filter, PI controller, the sample-synchronous loop kernel, loop analysis, and the combined executor loop node.</description>
  <maintainer email="maintainers@piezo-nanopositioning.org">Piezo nanopositioning maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>piezo_core</exec_depend>
  <exec_depend>piezo_feedforward</exec_depend>
  <exec_depend>piezo_msgs</exec_depend>
  <exec_depend>piezo_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
