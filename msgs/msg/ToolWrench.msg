# incise_msgs/ToolWrench: the force for a device (service incise/tool/wrench).
uint64 seq
uint64 stamp_ns          # CLOCK_MONOTONIC, ns
uint32 tool_id
uint32 flags             # 1 stale model, 2 limited, 4 passivity, 8 rejected input, 16 device silent
uint64 pose_seq          # the pose this force answers
uint64 pose_stamp_ns
float64[3] force         # N, on the hand, world frame
float64[3] torque        # N m, about the tool origin
uint64 offered_pose_stamp_ns   # newest pose offered when this was computed (lockstep replay)
uint64 offered_model_stamp_ns  # newest contact model offered
