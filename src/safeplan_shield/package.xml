<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>safeplan_shield</name>
  <version>0.1.0</version>
  <description>Safety shield of unsupervised action planning: clustered recovery buffer and action filter (Hsu, Huang, Ha).</description>
  <maintainer email="maintainers@safeplan.dev">safeplan maintainers</maintainer>
  <license>Apache-2.0</license>
  <!-- Every import of the Python code, as rosdep keys (tests/test_package_deps.py checks the list). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>  <!-- cmd_vel_node: Twist -->
  <exec_depend>std_srvs</exec_depend>  <!-- shield_node: ~/reset_bindings (Trigger) -->
  <exec_depend>safeplan_interfaces</exec_depend>  <!-- messages.py: the typed messages -->
  <exec_depend>python3-numpy</exec_depend>
  <!-- scikit-learn (benchmark.py); it also brings threadpoolctl (clustering.py), which has no rosdep key -->
  <exec_depend>python3-sklearn</exec_depend>
  <exec_depend>python3-scipy</exec_depend>  <!-- clustering.py: sparse one-hot member sums -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
