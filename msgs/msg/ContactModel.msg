# incise_msgs/ContactModel: the local contact model the fem publishes for the haptic loop
# (service incise/sim/contact).
uint64 seq
uint64 stamp_ns          # CLOCK_MONOTONIC, ns
uint32 tool_id
uint32 n_contacts
uint64 sim_step
uint64 pose_seq          # seq of this tool's newest device pose the step used (0: none)
float64[3] position      # the pose the model is valid near, m
float64[4] orientation   # x, y, z, w
float64[6] wrench        # force (N) and torque (N m) on the tool
float64[36] stiffness    # -d wrench / d twist, row-major, with the tissue's compliance
float64[36] penalty_stiffness
ContactPoint[64] contacts
