# The ROS 2 Jazzy PyPI wheels' export_<pkg>__rosidl_generator_pyExport.cmake files name the wheel
# builder's Python and numpy include dirs (/opt/python/cp311-cp311/...), which exist nowhere else,
# so CMake refuses those imported targets at generate time. At the end of configure, point every
# imported target that names them at this build's interpreter. A no-op on a normal ROS install.
function(safeplan_fix_wheel_include_dirs)
  set(python "${Python3_EXECUTABLE}")
  if(NOT python)
    find_program(python NAMES python3 python REQUIRED)
  endif()
  execute_process(COMMAND "${python}" -c "import sysconfig; print(sysconfig.get_paths()['include'])"
                  OUTPUT_VARIABLE python_include OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
  execute_process(COMMAND "${python}" -c "import numpy; print(numpy.get_include())"
                  OUTPUT_VARIABLE numpy_include OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
  get_property(targets DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(target IN LISTS targets)
    get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
    if(dirs AND "${dirs}" MATCHES "/opt/python/cp311-cp311/")
      list(TRANSFORM dirs REPLACE "^/opt/python/cp311-cp311/include/python3\\.11$" "${python_include}")
      list(TRANSFORM dirs REPLACE "^/opt/python/cp311-cp311/.*/numpy/_core/include$" "${numpy_include}")
      set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${dirs}")
    endif()
  endforeach()
endfunction()
cmake_language(DEFER DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}" CALL safeplan_fix_wheel_include_dirs)
