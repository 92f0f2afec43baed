"""Why a replan cannot go on, as types (after Nav2's planner exceptions): each failure names
itself with a stable code that `planner/path` carries in its `failure` field, and a message that
says what is wrong."""

from __future__ import annotations

from vmnav.shared.errors import VmnavError


class PlanningError(VmnavError):
    """A replan cannot go on: the mission ends with this reason."""

    code = "planning"


class GoalOutsideMap(PlanningError):
    code = "goal_outside_map"


class GoalOccupied(PlanningError):
    """The goal lies inside an obstacle of the occupancy map (one within its clearance is
    approached: core.py)."""

    code = "goal_occupied"


class StartOccupied(PlanningError):
    """The vehicle's estimated position lies outside the map or in an obstacle."""

    code = "start_occupied"


class NoPathFound(PlanningError):
    """The roadmap holds no path from the vehicle to the goal."""

    code = "no_path"


class TooManyReplans(PlanningError):
    code = "too_many_replans"


FAILURES = (GoalOutsideMap, GoalOccupied, StartOccupied, NoPathFound, TooManyReplans)
