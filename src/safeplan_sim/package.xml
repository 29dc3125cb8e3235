<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>safeplan_sim</name>
  <version>0.1.0</version>
  <description>MuJoCo safety tasks of safeplan with continuous cost and safety features.</description>
  <maintainer email="maintainers@safeplan.dev">safeplan maintainers</maintainer>
  <license>Apache-2.0</license>
  <!-- Every import of the Python code, as rosdep keys (tests/test_package_deps.py checks the list). -->
  <exec_depend>safeplan_interfaces</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>  <!-- the scene topics -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>safeplan_shield</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-pil</exec_depend>  <!-- Pillow: overlay.py -->
  <exec_depend>python3-imageio</exec_depend>  <!-- replay video; it also needs PyPI imageio-ffmpeg, no rosdep key -->
  <exec_depend>python3-mujoco-pip</exec_depend>  <!-- PyPI mujoco -->
  <exec_depend>python3-gymnasium-pip</exec_depend>  <!-- PyPI gymnasium -->
  <exec_depend>python3-gymnasium-robotics-pip</exec_depend>  <!-- PyPI gymnasium-robotics -->
  <exec_depend>mcap-ros2-support</exec_depend>  <!-- PyPI mcap-ros2-support, which brings PyPI mcap -->
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
