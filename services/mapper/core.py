"""The virtual-map builder service.

inputs:  slam/graph, slam/occupancy
outputs: map/virtual, mapper/timing (build wall time)

By default the map is built once, from the first graph and occupancy map it receives (the paper
builds the virtual map once at the start of a planning run); with `rebuild_on_graph` it is built
again whenever a newer graph arrives. In a mission the first graph and map are the prior
exploration's (`prior`), and the map is built at the first step.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from vmnav.services.mapper.builder import VirtualMapParams, build
from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import OccupancyGrid, PoseGraph, Timing


class Mapper:
    inputs = (topics.SLAM_GRAPH, topics.SLAM_OCCUPANCY)

    def __init__(self, name: str, params: VirtualMapParams, rebuild_on_graph: bool,
                 prior: tuple[PoseGraph, OccupancyGrid] | None = None) -> None:
        self.name, self.params, self.rebuild = name, params, rebuild_on_graph
        self.outputs = (topics.VIRTUAL_MAP, topics.timing(name))
        self.graph: PoseGraph | None = prior[0] if prior else None
        self.occupancy: OccupancyGrid | None = prior[1] if prior else None
        self.built = False

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        fresh = False
        for env in inbox:
            if env.topic == topics.SLAM_GRAPH:
                self.graph, fresh = env.decode(), True
            elif env.topic == topics.SLAM_OCCUPANCY:
                self.occupancy = env.decode()
        if self.graph is None or self.occupancy is None or (self.built and not
                                                            (self.rebuild and fresh)):
            return []
        wall0 = time.perf_counter()
        vmap = build(self.graph, self.occupancy, self.params, t_ns)
        self.built = True
        return [Envelope.wrap(topics.VIRTUAL_MAP, t_ns, vmap),
                Envelope.wrap(topics.timing(self.name), t_ns,
                              Timing(name="build", wall_s=time.perf_counter() - wall0))]
