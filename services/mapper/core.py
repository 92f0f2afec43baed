"""The virtual-map builder service.

inputs:  slam/graph, slam/graph_patch, slam/occupancy, slam/occupancy_patch
outputs: map/virtual, mapper/timing (build wall time)

By default the map is built once, from the first graph and occupancy map it receives (the paper
builds the virtual map once at the start of a planning run); with `rebuild_on_graph` it is built
again whenever a newer graph arrives. In a mission the first graph and map are the prior
exploration's (`prior`): that map is a function of the prior alone, so it is built with the
mapper, before the run starts (over Zenoh, while the other processes still start; not on the
first tick, which everybody waits for), and sent at the first step.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

from vmnav.services.mapper.builder import VirtualMapParams, build
from vmnav.shared import graph_feed, occupancy_feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import OccupancyGrid, PoseGraph, Timing, VirtualMap


class Mapper:
    inputs = (*graph_feed.TOPICS, *occupancy_feed.TOPICS)

    def __init__(self, name: str, params: VirtualMapParams, rebuild_on_graph: bool,
                 prior: tuple[PoseGraph, OccupancyGrid] | None = None,
                 prior_map: Callable[[], VirtualMap] | None = None) -> None:
        """`prior_map`: how to get the prior's map, stamped 0 (default: build it; a mission
        reads it from beside the prior when it was built before, services/mapper/prior_map.py)."""
        self.name, self.params, self.rebuild = name, params, rebuild_on_graph
        self.outputs = (topics.VIRTUAL_MAP, topics.timing(name))
        self.graph: PoseGraph | None = prior[0] if prior else None
        self.occupancy: OccupancyGrid | None = prior[1] if prior else None
        self.built = False
        # the prior's map, built ahead: (the graph and map it is of, the map, its wall time)
        self._ahead: tuple[PoseGraph, OccupancyGrid, VirtualMap, float] | None = None
        if self.graph is not None and self.occupancy is not None:
            wall0 = time.perf_counter()
            vmap = prior_map() if prior_map else build(self.graph, self.occupancy, params, 0)
            self._ahead = (self.graph, self.occupancy, vmap, time.perf_counter() - wall0)

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        if self.built and not self.rebuild:
            return []  # built once for the run: no later graph or map changes it
        fresh = False
        for env in inbox:
            if env.topic in graph_feed.TOPICS:
                self.graph, fresh = graph_feed.follow(self.graph, env), True
            elif env.topic in occupancy_feed.TOPICS:
                self.occupancy = occupancy_feed.follow(self.occupancy, env)
        if self.graph is None or self.occupancy is None or (self.built and not fresh):
            return []
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] is self.graph and ahead[1] is self.occupancy:
            vmap, wall_s = dataclasses.replace(ahead[2], stamp_ns=t_ns), ahead[3]
        else:
            wall0 = time.perf_counter()
            vmap = build(self.graph, self.occupancy, self.params, t_ns)
            wall_s = time.perf_counter() - wall0
        self.built = True
        return [Envelope.wrap(topics.VIRTUAL_MAP, t_ns, vmap),
                Envelope.wrap(topics.timing(self.name), t_ns, Timing(name="build", wall_s=wall_s))]
