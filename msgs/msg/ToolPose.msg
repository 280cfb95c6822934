# incise_msgs/ToolPose: a tool pose from a device (service incise/tool/pose). SI units, world frame.
uint64 seq
uint64 stamp_ns          # CLOCK_MONOTONIC, ns
uint32 tool_id
uint32 buttons           # a bit per device button
float64[3] position      # m
float64[4] orientation   # unit quaternion x, y, z, w (tool -> world)
float64 gripper          # opening in [0, 1], 0 = closed
