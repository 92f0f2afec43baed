"""A vmnav plugin: the strategy `nearest` (always the shortest candidate) and a planner service
`nearest-planner` that uses it, declared as entry points in pyproject.toml."""

from __future__ import annotations

from dataclasses import dataclass

from vmnav.services.planner.core import Planner
from vmnav.services.planner.strategies import Scored
from vmnav.services.planner.utility import Terms
from vmnav.shared.geometry import polyline_length
from vmnav.shared.world import load_world


@dataclass(frozen=True)
class Nearest:
    name: str = "nearest"
    requires: tuple = ()
    uses_revisits: bool = True

    def score(self, paths, beliefs):  # type: ignore[no-untyped-def]
        return [Scored(Terms(0.0, polyline_length(p), 0), -polyline_length(p)) for p in paths]


def make_strategy(config):  # type: ignore[no-untyped-def]
    return Nearest()


def make_planner(name, ctx):  # type: ignore[no-untyped-def]
    world = load_world(ctx.config.mission.world)
    return Planner(name, ctx.config.planner, Nearest(), world.bounds_m, ctx.seed)
