"""Guidance and control: pure pursuit along the current path, PID on velocities."""
