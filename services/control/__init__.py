"""Guidance and control: pure pursuit along the current path, PID on velocities, and the mission
supervisor that reports how the run is going."""
