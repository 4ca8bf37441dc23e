<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>piezo_bringup</name>
  <version>0.1.0</version>
  <description>Launch files, configuration, the project's process launcher, experiment campaign, report and bag tools.</description>
  <maintainer email="maintainers@piezo-nanopositioning.org">Piezo nanopositioning maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>piezo_core</exec_depend>
  <exec_depend>piezo_feedforward</exec_depend>
  <exec_depend>piezo_feedback</exec_depend>
  <exec_depend>piezo_plant_sim</exec_depend>
  <exec_depend>piezo_ident</exec_depend>
  <exec_depend>piezo_msgs</exec_depend>
  <exec_depend>piezo_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
