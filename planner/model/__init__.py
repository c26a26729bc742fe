"""The vehicle's model: cells and links, kinematics of the affine map, corridor geometry, poses fitted to cells."""
