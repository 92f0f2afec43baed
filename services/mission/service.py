"""Builds the mission service of a run: its goals from the mission config and the world, its
estimate from the pose source guidance steers on."""

from __future__ import annotations

from vmnav.services.mission.core import Mission
from vmnav.shared.config import MissionConfig
from vmnav.shared.messages import Goal
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import World, load_world, route_of


def goals_of(world: World, mission: MissionConfig) -> tuple[Goal, ...]:
    """What a run heads for, in order. A planned mission ('planner'): the world's goals
    `mission.goals`, or `mission.goal` alone; a driven route: where the route ends."""
    route = route_of(world, mission)  # validates the route
    if mission.route == "planner":
        points = [world.goal(n) for n in (mission.goals or (mission.goal,))]
    else:
        points = [(float(route[-1, 0]), float(route[-1, 1]))]
    return tuple(Goal(x_m=x, y_m=y, tolerance_m=world.goal_tolerance_m) for x, y in points)


def make(name: str, ctx: RunContext) -> Mission:
    world = load_world(ctx.config.mission.world)
    return Mission(name, goals_of(world, ctx.config.mission), ctx.config.control.pose_source)
