"""Builds guidance and control for a run: the route from the mission config and the world, the
PID feed-forward from the vehicle model's damping."""

from __future__ import annotations

import numpy as np

from vmnav.services.control.core import Control, Supervisor, tick_seconds
from vmnav.services.control.guidance import PurePursuit
from vmnav.services.control.pid import VelocityPid
from vmnav.shared.config import MissionConfig
from vmnav.shared.errors import ConfigError
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import World, load_world


def route_of(world: World, mission: MissionConfig) -> np.ndarray:
    """'explore': the world's exploration route; 'goalN': straight from the start to goal N;
    'planner': stay at the start until planner/path says where to go (to mission.goal)."""
    start = (world.start.x_m, world.start.y_m)
    if mission.route == "planner":
        if mission.goal not in (1, 2, 3):
            raise ConfigError("mission.route 'planner' needs mission.goal 1, 2 or 3")
        return np.array([start], dtype=float)
    if mission.route == "explore":
        return np.array(world.explore, dtype=float)
    if mission.route in ("goal1", "goal2", "goal3"):
        return np.array([start, world.goal(int(mission.route[-1]))], dtype=float)
    raise ConfigError(
        f"mission.route {mission.route!r}: use 'explore', 'goal1', 'goal2', 'goal3' or 'planner'"
    )


def make(name: str, ctx: RunContext) -> Control:
    c, v = ctx.config.control, ctx.config.sim.vehicle
    world = load_world(ctx.config.mission.world)
    route = route_of(world, ctx.config.mission)
    guidance = PurePursuit(c.cruise_speed_mps, c.lookahead_m, c.max_yaw_rate_radps,
                           c.slow_down_m, world.goal_tolerance_m)
    pid = VelocityPid(
        kp=np.array([c.surge_kp, c.sway_kp, c.yaw_kp]),
        ki=np.array([c.surge_ki, c.sway_ki, c.yaw_ki]),
        d_lin=np.array([v.damping_surge_ns_per_m, v.damping_sway_ns_per_m,
                        v.damping_yaw_nms_per_rad]),
        d_quad=np.array([v.quad_damping_surge_ns2_per_m2, v.quad_damping_sway_ns2_per_m2,
                         v.quad_damping_yaw_nms2_per_rad2]),
        tau_max=np.array([v.max_surge_n, v.max_sway_n, v.max_yaw_nm]),
        integral_limit=c.integral_limit,
    )
    goal = world.goal(ctx.config.mission.goal) if ctx.config.mission.route == "planner" \
        else tuple(route[-1])
    supervisor = Supervisor(tuple(goal), world.goal_tolerance_m)
    return Control(name, c.pose_source, route, guidance, pid, supervisor,
                   tick_seconds(ctx.config.run.tick_ns))
