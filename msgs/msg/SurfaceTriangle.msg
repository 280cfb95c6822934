# incise_msgs/SurfaceTriangle: one triangle of the deformed surface.
float32[9] vertices      # m, world frame: (x, y, z) of each of the 3 vertices
uint32 label             # the tissue label it bounds
