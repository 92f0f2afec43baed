"""Recorder service: writes everything a run publishes to MCAP."""
