"""Episodes, 3D gripper tracks, atomic segments, flow samples and the datasets over them."""
