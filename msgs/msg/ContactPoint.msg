# incise_msgs/ContactPoint: one contact of a contact model.
float64[3] point         # m, world frame
float64[3] normal        # unit, out of the tool
float64 depth            # m
float64 stiffness        # N/m
