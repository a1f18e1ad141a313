<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>touch_bridge</name>
  <version>0.1.0</version>
  <description>palpate touch bridge: camera, ray casting on the deformed surface, touch page and scripted strokes, Rerun live view; bridge node</description>
  <maintainer email="maintainers@palpate.invalid">palpate maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>msgs_py</exec_depend>
  <exec_depend>dual_model_sim</exec_depend>
  <exec_depend>dual_model_builder</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-websockets</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-trimesh</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-rerun-sdk-pip</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-scipy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
