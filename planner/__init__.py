"""ATUGV planner: vehicle model, affine kinematics, constraints, optimal-control planner."""
