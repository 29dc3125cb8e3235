<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>safeplan_learner</name>
  <version>0.1.0</version>
  <description>Learners of safeplan (PPO, TRPO, Lagrangian, CPO, buffer variants) and the safeplan command.</description>
  <maintainer email="maintainers@safeplan.dev">safeplan maintainers</maintainer>
  <license>Apache-2.0</license>
  <!-- Every import of the Python code, as rosdep keys (tests/test_package_deps.py checks the list).
       Optional, not declared: ray (the experiment ray backend, requirements-ray.txt). -->
  <exec_depend>safeplan_interfaces</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>  <!-- safeplan replay republishes the scene -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>safeplan_shield</exec_depend>
  <exec_depend>safeplan_sim</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-tensorboard-pip</exec_depend>  <!-- PyPI tensorboard, for torch.utils.tensorboard -->
  <exec_depend>python3-gymnasium-pip</exec_depend>  <!-- PyPI gymnasium -->
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
