"""The pose graph as SLAM publishes it: the whole graph now and then, patches in between.

At a keyframe SLAM publishes either the whole graph on `slam/graph` or, on `slam/graph_patch`,
what changed since its previous graph message: the keyframes that are new or whose pose or
marginal changed, and the factors added since (`PoseGraph.patch_since`). Between loop closures
that is the new keyframe, the 30 recent marginals SLAM recomputes (`slam.marginals_recent`) and
a factor or two, where the whole graph of a 700-keyframe prior is half a megabyte of JSON. A
graph whose keyframes changed by half or more goes out whole: a loop closure, and every graph
of an exploration's first 60 or so keyframes. Every consumer follows both and holds the graph a
whole message would give (`PoseGraph.patched`); recordings older than the patches carry whole
graphs only and read the same way. docs/DESIGN.md, "Topics and messages".
"""

from __future__ import annotations

from collections.abc import Iterable

from vmnav.shared import feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import PoseGraph

TOPICS = (topics.SLAM_GRAPH, topics.SLAM_GRAPH_PATCH)


def follow(current: PoseGraph | None, env: Envelope) -> PoseGraph | None:
    """The graph after `env` (a message of one of `TOPICS`; `feed.follow`)."""
    return feed.follow(topics.SLAM_GRAPH, current, env)


def last(envs: Iterable[Envelope]) -> tuple[PoseGraph, int] | None:
    """The graph after the last graph message of `envs`, with that message's stamp."""
    graph, stamp = None, 0
    for env in envs:
        if env.topic in TOPICS:
            graph, stamp = follow(graph, env), env.stamp_ns
    return None if graph is None else (graph, stamp)


class Sender:
    """What a SLAM publishes at each keyframe: the whole graph at the first, every
    `whole_every`-th and whenever half its keyframes or more changed (a loop closure), a patch
    at the others."""

    def __init__(self, whole_every: int) -> None:
        self.whole_every = whole_every
        self._previous: PoseGraph | None = None
        self._since_whole = 0

    def message(self, graph: PoseGraph) -> tuple[str, PoseGraph]:
        """(topic, message) that brings a follower from the previous graph to `graph`."""
        prev, self._previous = self._previous, graph
        if prev is not None and self._since_whole + 1 < self.whole_every \
                and _extends(graph, prev):
            patch = graph.patch_since(prev)
            if 2 * len(patch.keys) < len(graph.keys):
                self._since_whole += 1
                return topics.SLAM_GRAPH_PATCH, patch
        self._since_whole = 0
        return topics.SLAM_GRAPH, graph


def _extends(graph: PoseGraph, prev: PoseGraph) -> bool:
    """Whether `graph`'s factors begin with `prev`'s (a SLAM's factors only grow; checked at
    the last of them)."""
    n = len(prev.factors)
    return len(graph.factors) >= n and (n == 0 or graph.factors[n - 1] == prev.factors[-1])
