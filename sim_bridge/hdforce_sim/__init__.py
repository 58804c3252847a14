"""MuJoCo simulation of harmonic-drive joint modules on a constraint surface, and its
ROS 2 bridge node."""
