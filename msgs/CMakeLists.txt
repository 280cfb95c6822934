# ROS 2 build of incise's message types (the Rust crate in this folder is built by cargo).
cmake_minimum_required(VERSION 3.8)
project(incise_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ToolPose.msg"
  "msg/ToolWrench.msg"
  "msg/ContactPoint.msg"
  "msg/ContactModel.msg"
  "msg/SimStats.msg"
  "msg/SurfaceTriangle.msg"
  "msg/Surface.msg"
)
ament_package()
