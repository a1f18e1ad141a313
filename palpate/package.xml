<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>palpate</name>
  <version>0.1.0</version>
  <description>palpate front: the `palpate` command line (build, info, cut, up, demo) and the launcher of the node set, and a pytest plugin with in-process node-set fixtures; stands on the builder, the sim and the bridge</description>
  <maintainer email="maintainers@palpate.invalid">palpate maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>msgs_py</exec_depend>
  <exec_depend>dual_model_builder</exec_depend>
  <exec_depend>dual_model_sim</exec_depend>
  <exec_depend>touch_bridge</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <!-- palpate.testing drives the node set over the wire contract -->
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosidl_generator_py</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- palpate palpate: the map's interpolation onto the surface -->
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-trimesh</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the pytest plugin (palpate.pytest_plugin) needs pytest at run time, not only in tests -->
  <exec_depend>python3-pytest</exec_depend>

  <!-- recordings (palpate record, replay, info) and the replay's Rerun rendering -->
  <exec_depend>python3-mcap-pip</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-rerun-sdk-pip</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
