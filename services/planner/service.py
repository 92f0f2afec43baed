"""Builds the planner of a run: its strategy by name, the map bounds from the mission's world."""

from __future__ import annotations

from vmnav.services.planner.core import Planner
from vmnav.services.planner.strategies import make_strategy
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import load_world


def make(name: str, ctx: RunContext) -> Planner:
    cfg = ctx.config.planner
    strategy = make_strategy(cfg.strategy, cfg.alpha_per_m, cfg.utility_step_m)
    world = load_world(ctx.config.mission.world)
    return Planner(name, cfg, strategy, world.bounds_m, ctx.seed)
