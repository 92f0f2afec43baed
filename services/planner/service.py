"""Builds the planner of a run: its strategy by name, the map bounds from the mission's world;
for `em`, its parameters from the SLAM's keyframe rule and noise, the sonar and the mapper."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from vmnav.services.planner.actions import import_clustering
from vmnav.services.planner.core import Planner
from vmnav.services.planner.strategies import (
    HEADING_STRATEGIES,
    STRATEGIES,
    make_strategy,
    plugin_strategy,
)
from vmnav.shared.config import VmnavConfig
from vmnav.shared.errors import ConfigError
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import load_world

if TYPE_CHECKING:
    from vmnav.services.planner.em import EmParams
    from vmnav.services.planner.heading import HeadingParams


def em_params(config: VmnavConfig) -> EmParams:
    # imported here: only `em` needs them (GTSAM, the mapper's numba kernels), and a planner
    # process of another strategy starts a second sooner without them
    from vmnav.services.mapper.service import params_of
    from vmnav.services.planner.em import EmParams

    slam, sonar, em, pc = config.slam, config.sim.sonar, config.em, config.planner
    if slam.ahrs_bias_factors:
        # its belief propagation numbers the graph's variables as poses only
        raise ConfigError("the em planner does not predict the AHRS bias factors: plan with "
                          "another strategy, or set slam.ahrs_bias_factors = false")
    icp, loop = np.diag(np.square(slam.icp_sigmas)), np.diag(np.square(slam.loop_sigmas))
    return EmParams(
        alpha_per_m=pc.alpha_per_m, step_m=pc.utility_step_m,
        keyframe_distance_m=slam.keyframe_distance_m,
        keyframe_angle_rad=math.radians(slam.keyframe_angle_deg),
        odometry_cov=np.diag(np.square(slam.odometry_sigmas)), icp_cov=icp,
        # the SLAM's loop noise is its floor plus the match's own covariance, which only ICP
        # on real scans gives
        loop_cov=loop, heading_sigma_rad=slam.heading_sigma_rad,
        loop_search_radius_m=slam.loop_search_radius_m,
        loop_min_separation=slam.loop_min_separation,
        loop_max_heading_rad=math.radians(slam.loop_max_heading_deg),
        range_m=sonar.range_max_m, aperture_min_rad=math.radians(sonar.aperture_min_deg),
        aperture_max_rad=math.radians(sonar.aperture_max_deg), p_detect=em.p_detect,
        min_points=em.min_points, point_voxel_m=em.point_voxel_m,
        occupied_percent=pc.occupied_percent, marginal_tolerance=em.marginal_tolerance,
        vmap=params_of(config), cells=em.cells)


def heading_params(config: VmnavConfig) -> HeadingParams:
    from vmnav.services.mapper.service import params_of
    from vmnav.services.planner.heading import HeadingParams

    pc = config.planner
    return HeadingParams(alpha_per_m=pc.alpha_per_m, step_m=pc.utility_step_m,
                         sector_rad=math.radians(pc.heading_sector_deg),
                         gate_rad=math.radians(config.slam.loop_max_heading_deg),
                         vmap=params_of(config))


def make(name: str, ctx: RunContext) -> Planner:
    """The planner of a run, with its strategy: built in, or installed (`vmnav.strategies`)."""
    cfg = ctx.config.planner
    if cfg.strategy in STRATEGIES:
        em = em_params(ctx.config) if cfg.strategy == "em" else None
        heading = heading_params(ctx.config) if cfg.strategy in HEADING_STRATEGIES else None
        strategy = make_strategy(cfg.strategy, cfg.alpha_per_m, cfg.utility_step_m, em,
                                 heading)
    else:
        strategy = plugin_strategy(cfg.strategy, ctx.config)
    if cfg.n_pr > 0 and strategy.uses_revisits:
        # it will cluster at its first plan: import scikit-learn now, while the run is still
        # starting (over Zenoh, in parallel with the other processes' own imports), not in the
        # middle of the first tick
        import_clustering()
    world = load_world(ctx.config.mission.world)
    return Planner(name, cfg, strategy, world.bounds_m, ctx.seed)
