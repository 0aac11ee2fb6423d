"""The embedded simulator: a UR5e-like arm, a ray-cast RGB-D camera, workcells and objects."""
