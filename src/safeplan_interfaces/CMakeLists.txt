cmake_minimum_required(VERSION 3.8)
project(safeplan_interfaces)

# Building against the ROS 2 PyPI wheels needs one path fix (see the file).
include(cmake/fix_wheel_include_dirs.cmake)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Step.msg"
  "msg/StepBatch.msg"
  "msg/Action.msg"
  "msg/ActionBatch.msg"
  "msg/Intervention.msg"
  "msg/InterventionBatch.msg"
  "msg/Recovery.msg"
  "msg/RecoveryPlan.msg"
  "msg/PolicyInfo.msg"
  "msg/PolicyInfoBatch.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
