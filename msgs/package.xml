<?xml version="1.0"?>
<!-- incise's own message types as a ROS 2 interface package: put msgs/ in a colcon workspace
     (src/incise_msgs -> this folder) and `colcon build`; recordings embed the same .msg texts. -->
<package format="3">
  <name>incise_msgs</name>
  <version>0.1.0</version>
  <description>incise tool poses, forces, contact models, fem statistics and surfaces</description>
  <maintainer email="incise@example.invalid">incise developers</maintainer>
  <license>MIT OR Apache-2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
