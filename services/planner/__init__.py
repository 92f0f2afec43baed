"""The receding-horizon planner: an OMPL roadmap searched by A*, shortest-distance and
place-revisiting actions, and strategies (vm, sd) that choose among the candidate paths."""
