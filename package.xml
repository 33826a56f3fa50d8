<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rangereg_ros</name>
  <version>0.1.0</version>
  <description>
    Range-scan registration for ROS 2: ICP organised by the Rusinkiewicz-Levoy stages
    (sampling, matching, weighting, rejection, error metric, minimisation) over point sets,
    polylines, meshes and implicit/parametric models, a scan-alignment node, bag tools,
    and nonrigid Gaussian-RBF surface-motion analysis.
  </description>
  <maintainer email="dev@rangereg.invalid">rangereg_ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- /tf and /tf_static; tf2_ros is used when installed (optional, not required).
       Where tf2_msgs is missing (PyPI-only ROS) `make` generates it from interfaces/. -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- numba: compiled kernels (rosdep key python3-numba; requirements.txt pins numba 0.68.1) -->
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- kiss-icp (cross-check) and rosbags (bag tools) have no rosdep keys: pip install them
       (requirements.txt pins both). -->
  <!-- rangereg sweep runs on Dask: dask[distributed] and distributed have no rosdep keys
       either (an exec_depend on a missing key stops `rosdep install`): pip install them
       (requirements.txt pins both). -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
