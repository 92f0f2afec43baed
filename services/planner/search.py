"""Utility search (not the paper's): the roadmap path that maximises a relative utility.

Algorithm 1 gives a replan few candidates: the shortest path, and detours through the N_pr
place-revisiting targets nearest to it. A route that follows structure farther from the shortest
path is never among them, whatever the utility would say of it: on the built-in marina, goal 2's
route along the south pier and up past the barge fleet (1.46x the shortest, the world file's
`[tradeoff]`) keeps the prior's views in sight all the way, but every revisiting target lies on
the circles around the start and the goal, which the straight line touches.

`vm-rel` and `vm-heading-rel` count every crossed cell at a cost of at least 0 (utility.py), so
their utility is, but for the cells two consecutive edges share, minus a sum of non-negative costs
per roadmap edge: alpha times its length plus the cells it crosses. A* over the roadmap with
those weights (alpha times the distance to go is an admissible heuristic) finds the roadmap path
that maximises it. `vm-rel-search` and `vm-heading-rel-search` offer that path as one more
candidate (kind "search"; the vehicle follows it for d_sd, then replans). The strategy still
scores every candidate over its whole path, exactly, and chooses: the search adds a candidate, it
does not decide.

Both also count a cell outside the virtual map as unobserved (the prior), in the search and in
their scores (`CostMap.padded`): otherwise the cheapest way would leave the mapped area, where
nothing is counted.

An extension of the paper's method, not the paper's: issue 12 of the project's tracker.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import sparse

from vmnav.services.planner.astar import Graph
from vmnav.services.planner.roadmap import Roadmap, Route
from vmnav.shared.geometry import polyline_length

# the cost of segments (starts (N, 2), ends (N, 2)) -> (N,), each at least 0
SegmentCosts = Callable[[np.ndarray, np.ndarray], np.ndarray]


class UtilitySearch:
    """A* over a roadmap with edge weights alpha * length + the segment cost of each direction.
    The costs of the roadmap's edges are computed once per cost source (`key`, compared by
    identity: a new virtual map gives new costs); the weighted graph once per set of valid
    edges."""

    def __init__(self) -> None:
        self._key: Any = None
        self._forward = np.zeros(0)
        self._backward = np.zeros(0)
        self._valid: np.ndarray | None = None
        self._graph: Graph | None = None

    def route(self, roadmap: Roadmap, key: Any, costs: SegmentCosts, alpha_per_m: float,
              p: np.ndarray, q: np.ndarray, p_clearance: bool = True,
              q_clearance: bool = True) -> Route | None:
        """The cheapest path from p to q: straight when that is free and cheapest, else through
        the roadmap's valid edges; None when the roadmap joins neither."""
        assert roadmap.map is not None, "update() the roadmap with a map first"
        p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        graph = self._weighted(roadmap, key, costs, alpha_per_m)
        best: tuple[float, np.ndarray] | None = None
        if roadmap.map.segment_free(p, q, roadmap.step, p_clearance, q_clearance):
            best = (self._link_costs(p[None], q[None], costs, alpha_per_m)[0],
                    np.array([p, q]))
        src = roadmap.links(p, p_clearance)
        dst = roadmap.links(q, q_clearance)
        if src and dst:
            s_nodes, d_nodes = list(src), list(dst)
            s_cost = self._link_costs(np.repeat(p[None], len(s_nodes), 0),
                                      roadmap.xy[s_nodes], costs, alpha_per_m)
            d_cost = self._link_costs(roadmap.xy[d_nodes],
                                      np.repeat(q[None], len(d_nodes), 0), costs, alpha_per_m)
            found = graph.search(dict(zip(s_nodes, s_cost.tolist(), strict=True)),
                                 dict(zip(d_nodes, d_cost.tolist(), strict=True)),
                                 (float(q[0]), float(q[1])), h_scale=alpha_per_m)
            if found is not None and (best is None or found[1] < best[0]):
                best = (found[1], np.vstack([p, roadmap.xy[found[0]], q]))
        if best is None:
            return None
        return Route(best[1], polyline_length(best[1]))

    @staticmethod
    def _link_costs(a: np.ndarray, b: np.ndarray, costs: SegmentCosts,
                    alpha_per_m: float) -> np.ndarray:
        return alpha_per_m * np.hypot(*(b - a).T) + costs(a, b)

    def _weighted(self, roadmap: Roadmap, key: Any, costs: SegmentCosts,
                  alpha_per_m: float) -> Graph:
        if key is not self._key or len(self._forward) != len(roadmap.edges):
            a, b = roadmap.xy[roadmap.edges[:, 0]], roadmap.xy[roadmap.edges[:, 1]]
            self._forward, self._backward = costs(a, b), costs(b, a)
            self._key, self._graph = key, None
        if self._graph is None or self._valid is None or not np.array_equal(self._valid,
                                                                            roadmap.valid):
            self._valid = roadmap.valid.copy()
            e = roadmap.edges[self._valid]
            length = alpha_per_m * roadmap.lengths[self._valid]
            w = np.concatenate([length + self._forward[self._valid],
                                length + self._backward[self._valid]])
            n = len(roadmap.xy)
            # a directed graph: a heading map costs an edge differently each way
            m = sparse.csr_matrix((w, (np.concatenate([e[:, 0], e[:, 1]]),
                                       np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n))
            m.sort_indices()
            self._graph = Graph(roadmap.xy, m.indptr, m.indices, m.data)
        return self._graph
