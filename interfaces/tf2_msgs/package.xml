<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- Jazzy's tf2_msgs messages (TFMessage, TF2Error; not its service and action), generated
       by `make` only where no tf2_msgs is importable (PyPI-only ROS). Same definitions, so
       the same RIHS01 type hashes (test/test_tf2_msgs.py checks them). -->
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>tf2_msgs/TFMessage and TF2Error for environments without tf2.</description>
  <maintainer email="dev@rangereg.invalid">rangereg_ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
