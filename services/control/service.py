"""Builds guidance and control for a run: the route from the mission config and the world, the
PID feed-forward from the vehicle model's damping."""

from __future__ import annotations

import numpy as np

from vmnav.services.control.core import Control, tick_seconds
from vmnav.services.control.guidance import PurePursuit
from vmnav.services.control.pid import VelocityPid
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import load_world, route_of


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
    return Control(name, c.pose_source, route, guidance, pid, tick_seconds(ctx.config.run.tick_ns))
