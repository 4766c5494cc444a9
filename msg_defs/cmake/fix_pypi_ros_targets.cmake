# The ros-jazzy-* PyPI wheels were built in a manylinux container and export their
# *__rosidl_generator_py targets with include dirs from that container
# (/opt/python/cp311-cp311/...), which do not exist here. Replace them with the headers of the
# interpreter we build for. In a regular ROS install the paths exist and nothing changes.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_property(_unpose_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_target IN LISTS _unpose_imported)
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(_dirs AND "${_dirs}" MATCHES "/opt/python/")
      set_target_properties(${_target} PROPERTIES
        INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endif()
endforeach()
