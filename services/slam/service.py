"""Builds the SLAM service of a run: dead reckoning from the launch point, the occupancy grid
over the operating area of the mission's world."""

from __future__ import annotations

from typing import Any

from vmnav.services.slam.ahrs import AhrsParams
from vmnav.services.slam.core import Slam
from vmnav.services.slam.ekf import DeadReckoning
from vmnav.services.slam.loops import LoopCloser, LoopParams
from vmnav.services.slam.occupancy import DeformableOccupancy
from vmnav.shared.prior import load_prior
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import load_world


def make(name: str, ctx: RunContext) -> Slam:
    return build(name, ctx)


def build(name: str, ctx: RunContext, kind: type[Slam] = Slam, **kwargs: Any) -> Slam:
    """The SLAM service of class `kind` (Slam or a subclass, with its own `kwargs`)."""
    cfg = ctx.config.slam
    world = load_world(ctx.config.mission.world)  # the launch point and the operating area
    start = (world.start.x_m, world.start.y_m, world.start.yaw_rad)
    dr = DeadReckoning.from_config(start, ctx.config)
    m = cfg.occupancy_margin_m
    x0, y0, x1, y1 = world.bounds_m
    occupancy = DeformableOccupancy((x0 - m, y0 - m, x1 + m, y1 + m), cfg.occupancy_resolution_m,
                                    cfg.occupancy_hit, cfg.occupancy_miss, cfg.occupancy_clamp)
    loops = LoopCloser(LoopParams.from_config(cfg, ctx.config.sim.sonar))
    if cfg.ahrs_bias_factors:
        kwargs.setdefault("ahrs_params", AhrsParams.from_imu(ctx.config.sim.imu))
    slam = kind(name, cfg, dr, occupancy, loops, **kwargs)
    if ctx.config.mission.prior is not None:
        prior = load_prior(ctx.config.mission.prior)
        slam.load_prior(prior.graph, prior.scans)
        occupancy.set_base(prior.occupancy)
    return slam
