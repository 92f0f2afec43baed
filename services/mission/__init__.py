"""Mission supervision: the goals a run heads for, in order, and how the run is going."""
