<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>topnet_ros</name>
  <version>0.1.0</version>
  <description>
    LiDAR object detection on multi-layer top-view grid maps (Wirges et al., ITSC 2018,
    "TopNet"): PointCloud2 in, rotated 3D boxes (vision_msgs/Detection3DArray) and the grid
    map layers (nav_msgs/OccupancyGrid, grid_map_msgs/GridMap) out.
  </description>
  <maintainer email="maintainers@topnet-ros.dev">topnet_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>vision_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- torch, numba and rosbags are pip requirements: see README.md. -->

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
