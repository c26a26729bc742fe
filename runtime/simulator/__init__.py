"""Pieces of the simulator without I/O: forward kinematics and the robot and servo models."""
