"""A planner that always takes the shortest candidate: the real planner core (roadmap, A*,
actions), with a strategy that scores a path by its length alone and reads no virtual map."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vmnav.services.planner.core import Planner
from vmnav.services.planner.strategies import Beliefs, Scored
from vmnav.services.planner.utility import Terms
from vmnav.shared.geometry import polyline_length
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import load_world


@dataclass(frozen=True)
class NearestFirst:
    name: str = "nearest"
    requires: tuple[str, ...] = ()
    uses_revisits: bool = True  # offered the place-revisiting actions too, it never takes one

    def score(self, paths: Sequence[np.ndarray], beliefs: Beliefs) -> list[Scored]:
        return [Scored(Terms(0.0, polyline_length(p), 0), -polyline_length(p)) for p in paths]


def make(name: str, ctx: RunContext) -> Planner:
    world = load_world(ctx.config.mission.world)
    return Planner(name, ctx.config.planner, NearestFirst(), world.bounds_m, ctx.seed)
