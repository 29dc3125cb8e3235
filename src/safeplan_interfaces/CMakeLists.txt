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

# Each type-support library compiles as one unit per target instead of one per message: the
# headers they all include are parsed once (build 35 s -> 15 s on 2 cores; the same exported
# symbols, checked with nm). The C generator's files define same-named statics, so it stays as is.
foreach(suffix IN ITEMS c cpp fastrtps_c fastrtps_cpp introspection_c introspection_cpp)
  set(target ${PROJECT_NAME}__rosidl_typesupport_${suffix})
  if(TARGET ${target})
    set_target_properties(${target} PROPERTIES UNITY_BUILD ON)
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
