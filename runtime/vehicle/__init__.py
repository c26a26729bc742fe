"""The vehicle side: robot agents, their I/O profiles, the measured state of the vehicle, elbow homing."""
