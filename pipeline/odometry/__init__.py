"""Odometry: how the robot moved between frames, with its uncertainty (KISS-ICP for 3D clouds)."""
