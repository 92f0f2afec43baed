"""Builds the virtual-map builder of a run: its grid from the mapper config, its sensor model from
the sonar's (range, aperture, noise)."""

from __future__ import annotations

import math

from vmnav.services.mapper.builder import VirtualMapParams
from vmnav.services.mapper.core import Mapper
from vmnav.services.mapper.prior_map import prior_map
from vmnav.shared.config import VmnavConfig
from vmnav.shared.prior import load_prior
from vmnav.shared.wiring import RunContext


def params_of(config: VmnavConfig) -> VirtualMapParams:
    m, sonar = config.mapper, config.sim.sonar
    return VirtualMapParams(
        resolution_m=m.resolution_m, prior_sigma_m=m.prior_sigma_m, range_m=sonar.range_max_m,
        aperture_min_rad=math.radians(sonar.aperture_min_deg),
        aperture_max_rad=math.radians(sonar.aperture_max_deg),
        sigma_bearing_rad=sonar.sigma_bearing_rad, sigma_range_m=sonar.sigma_range_m,
        occupied_percent=m.occupied_percent, free_percent=m.free_percent,
        beam_step_rad=math.radians(m.beam_step_deg), ray_step_m=m.ray_step_m,
        cap_at_prior=m.cap_at_prior)


def make(name: str, ctx: RunContext) -> Mapper:
    params, path = params_of(ctx.config), ctx.config.mission.prior
    if path is None:
        return Mapper(name, params, ctx.config.mapper.rebuild_on_graph)
    loaded = load_prior(path)
    return Mapper(name, params, ctx.config.mapper.rebuild_on_graph,
                  (loaded.graph, loaded.occupancy),
                  lambda: prior_map(path, loaded.graph, loaded.occupancy, params))
