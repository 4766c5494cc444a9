cmake_minimum_required(VERSION 3.16)
project(unpose_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

# The PyPI ROS wheels bake a non-existent Python include dir into their exported targets;
# point them at this interpreter's headers (no-op in a regular ROS install).
include(${CMAKE_CURRENT_LIST_DIR}/../cmake/fix_pypi_ros_targets.cmake OPTIONAL)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Keyframe.msg"
  "msg/PriorViews.msg"
  "msg/GaussianField.msg"
  "msg/ObjectState.msg"
  "msg/ObjectArray.msg"
  "msg/KeyframePoses.msg"
  "msg/ObjectSymmetry.msg"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
