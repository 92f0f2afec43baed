"""A* over a frozen roadmap (Hart, Nilsson & Raphael 1968), with a Euclidean heuristic.

The roadmap is an undirected graph in compressed sparse rows (`indptr`, `indices`, `weights`,
as `scipy.sparse.csr_matrix` stores it). A query may start from several nodes at once and end at
several (a position off the roadmap is linked to the nodes it sees, each link with its length),
so one search answers "from here to there" without inserting temporary nodes.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping

import numpy as np


class Graph:
    def __init__(self, xy: np.ndarray, indptr: np.ndarray, indices: np.ndarray,
                 weights: np.ndarray) -> None:
        self.xy = np.asarray(xy, dtype=float)
        # plain Python lists: a heap search touches single elements, which lists serve fastest
        self._ptr = np.asarray(indptr).tolist()
        self._idx = np.asarray(indices).tolist()
        self._w = np.asarray(weights, dtype=float).tolist()
        self._x = self.xy[:, 0].tolist()
        self._y = self.xy[:, 1].tolist()

    @property
    def size(self) -> int:
        return len(self._x)

    def search(self, sources: Mapping[int, float], targets: Mapping[int, float],
               goal_xy: tuple[float, float], h_scale: float = 1.0
               ) -> tuple[list[int], float] | None:
        """The cheapest node sequence from any source (entered at its cost) to any target (left
        at its cost): (nodes, total cost), or None when no target is reachable.

        The heuristic h_scale * |node - goal_xy| is admissible when no edge costs less than
        h_scale times its length and every target's leaving cost is at least h_scale times its
        distance to goal_xy (true for straight links to the goal, h_scale 1, on lengths)."""
        gx, gy = goal_xy
        xs, ys, ptr, idx, w = self._x, self._y, self._ptr, self._idx, self._w
        best: dict[int, float] = {}
        parent: dict[int, int] = {}
        heap: list[tuple[float, float, int]] = []
        for n, c in sources.items():
            if c < best.get(n, math.inf):
                best[n] = c
                parent[n] = -1
                heapq.heappush(heap, (c + h_scale * math.hypot(xs[n] - gx, ys[n] - gy), c, n))
        done: set[int] = set()
        end, end_cost = -1, math.inf
        while heap:
            f, g, n = heapq.heappop(heap)
            if f >= end_cost:
                break
            if n in done:
                continue
            done.add(n)
            leave = targets.get(n)
            if leave is not None and g + leave < end_cost:
                end, end_cost = n, g + leave
            for e in range(ptr[n], ptr[n + 1]):
                m = idx[e]
                c = g + w[e]
                if c < best.get(m, math.inf):
                    best[m] = c
                    parent[m] = n
                    heapq.heappush(heap, (c + h_scale * math.hypot(xs[m] - gx, ys[m] - gy),
                                          c, m))
        if end < 0:
            return None
        nodes = [end]
        while parent[nodes[-1]] >= 0:
            nodes.append(parent[nodes[-1]])
        return nodes[::-1], end_cost
