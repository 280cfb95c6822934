# incise_msgs/Surface: the deformed surface as a triangle list (service incise/sim/surface).
uint64 seq
uint64 stamp_ns          # CLOCK_MONOTONIC, ns
uint64 sim_step          # the fem step it shows
SurfaceTriangle[] triangles
