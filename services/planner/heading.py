"""`vm-heading`: the paper's virtual-map utility with a virtual map per heading.

The paper's virtual map credits a cell whatever heading a path crosses it in. A forward-looking
sonar closes a loop only between views of similar heading (the SLAM's loop search takes
candidates within `slam.loop_max_heading_deg` = 30 deg of the new keyframe's heading), so a
revisit in the opposite direction to the prior's views closes nothing. On the built-in marina,
missions drive the exploration's circuit the other way and close no loops against the prior
(README, "What to expect"), yet `vm` credits those cells as if they would.

This variant keeps the paper's utility and its alpha,

    U(X) = - sum over the cells X crosses of log det Sigma_v(cell, heading)  -  alpha * length(X)

but takes each cell's Sigma_v from a virtual map built only from the keyframes whose heading lies
within the loop gate of the heading the path crosses the cell in. The headings are binned in
sectors of `planner.heading_sector_deg` (15 deg): the map of sector s is built by the mapper's own
builder from the keyframes within `slam.loop_max_heading_deg` of the sector's centre, so a path's
heading is at most half a sector further from the keyframes counted than the loop gate. A cell a
path crosses in several headings counts once, at its best. The maps are built once, from the
first graph and occupancy map the strategy is given (the mapper builds `map/virtual` once too).

`vm-heading-rel` reads the same maps and counts each cell as `vm-rel` does (utility.py), relative
to the best cell of any sector, L_min, so that length is never a reward on a well-localised prior
(issue 12, cause 5) while a cell seen in the path's heading still costs less than one that was not.

`vm-heading-rel-search` is `vm-heading-rel` with the utility search's candidate (search.py): its
maps grown to the planner's bounds, each new cell unobserved, and each roadmap edge costed in
each direction, since a heading map counts a cell by the heading it is crossed in.

It is an extension of the paper's method, not the paper's: issue 12 of the project's tracker.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vmnav.services.mapper.builder import Grid, IncrementalMap, VirtualMapParams
from vmnav.services.planner.strategies import Beliefs, Scored, segment_uncertainty
from vmnav.services.planner.utility import (
    Terms,
    grid_cells,
    pad_grids,
    samples_with_headings,
    utility,
)
from vmnav.shared import topics
from vmnav.shared.errors import ConfigError
from vmnav.shared.geometry import wrap_angles
from vmnav.shared.messages import OccupancyGrid, PoseGraph

if TYPE_CHECKING:
    from vmnav.services.planner.search import SegmentCosts


@dataclass(frozen=True)
class HeadingParams:
    alpha_per_m: float
    step_m: float
    sector_rad: float  # width of a heading sector
    gate_rad: float  # keyframes within this of a sector's centre build its map
    vmap: VirtualMapParams


class HeadingCostMap:
    """log det Sigma_v per (heading sector, cell) of one graph and occupancy map."""

    def __init__(self, graph: PoseGraph, occupancy: OccupancyGrid, p: HeadingParams) -> None:
        grid = Grid.of(occupancy, p.vmap)
        self.origin = np.asarray(grid.origin, dtype=float)
        self.res = float(p.vmap.resolution_m)
        self.shape: tuple[int, int] = grid.classes.shape
        self.sectors = max(1, int(round(2.0 * math.pi / p.sector_rad)))
        self.width = 2.0 * math.pi / self.sectors
        inc = IncrementalMap(grid, p.vmap)
        theta = np.array([q[2] for q in graph.poses], dtype=float)
        covs = np.asarray(graph.covariances, dtype=float).reshape(-1, 3, 3)
        self.logdet = np.empty((self.sectors, grid.size))
        self.keyframes = np.zeros(self.sectors, dtype=np.int64)  # how many built each
        for s in range(self.sectors):
            idx = np.flatnonzero(np.abs(wrap_angles(theta - s * self.width)) <= p.gate_rad)
            snap = inc.build([graph.keys[i] for i in idx], [graph.poses[i] for i in idx],
                             covs[idx])
            self.logdet[s] = snap.logdet
            self.keyframes[s] = len(idx)
        self.logdet_min = float(self.logdet.min()) if self.logdet.size else 0.0

    def pad(self, bounds_m: tuple[float, float, float, float]) -> None:
        """Grow every sector's map, on its lattice, to cover `bounds_m`; the new cells hold
        the sector's worst value, an unobserved cell's (`CostMap.padded`)."""
        rows, cols = self.shape
        origin, self.shape, grids = pad_grids(
            [g.reshape(rows, cols) for g in self.logdet], self.origin, self.res, bounds_m)
        self.origin = origin
        self.logdet = np.stack([g.reshape(-1) for g in grids])

    def sector_of(self, heading: np.ndarray) -> np.ndarray:
        return np.round(np.mod(heading, 2.0 * np.pi) / self.width).astype(np.int64) % self.sectors

    def terms_of(self, paths: Sequence[np.ndarray], step_m: float,
                 relative: bool = False) -> list[Terms]:
        """Per path: the sum of its crossed cells' log det, each in the sector it is crossed
        in (relative: minus L_min, the best cell of every sector), its length and its cells."""
        x, y, pid, lengths, heading = samples_with_headings(paths, step_m)
        inside, cell = grid_cells(x, y, self.origin, self.res, self.shape)
        n = self.shape[0] * self.shape[1]
        cost = self.logdet[self.sector_of(heading[inside]), cell]
        if relative:
            cost = cost - self.logdet_min
        key = pid[inside] * n + cell
        # each (path, cell) once, at the lowest cost of the headings it is crossed in
        order = np.lexsort((cost, key))
        key, cost = key[order], cost[order]
        first = np.concatenate([[True], key[1:] != key[:-1]]) if len(key) else key.astype(bool)
        p_of = key[first] // n
        sums = np.bincount(p_of, weights=cost[first], minlength=len(paths))
        counts = np.bincount(p_of, minlength=len(paths))
        return [Terms(float(u), float(d), int(c))
                for u, d, c in zip(sums, lengths, counts, strict=True)]


class HeadingVirtualMapStrategy:
    requires: tuple[str, ...] = (topics.SLAM_GRAPH,)
    uses_revisits = True

    def __init__(self, params: HeadingParams, relative: bool = False,
                 search: bool = False) -> None:
        if search and not relative:
            raise ConfigError("the utility search needs relative costs "
                              "(vm-heading-rel-search)")
        self.params = params
        self.relative = relative  # vm-heading-rel
        self.searches = search  # vm-heading-rel-search
        self.alpha_per_m = params.alpha_per_m
        self.name = ("vm-heading-rel-search" if search else "vm-heading-rel" if relative
                     else "vm-heading")
        self.costmap: HeadingCostMap | None = None

    def _costmap(self, beliefs: Beliefs) -> HeadingCostMap:
        if self.costmap is None:
            assert beliefs.graph is not None and beliefs.occupancy is not None
            self.costmap = HeadingCostMap(beliefs.graph, beliefs.occupancy, self.params)
            if self.searches and beliefs.bounds_m is not None:
                self.costmap.pad(beliefs.bounds_m)
        return self.costmap

    def score(self, paths: Sequence[np.ndarray], beliefs: Beliefs) -> list[Scored]:
        terms = self._costmap(beliefs).terms_of(paths, self.params.step_m, self.relative)
        return [Scored(t, utility(t, self.params.alpha_per_m)) for t in terms]

    def segment_costs(self, beliefs: Beliefs) -> tuple[object, SegmentCosts]:
        costmap = self._costmap(beliefs)

        def costs(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
            return segment_uncertainty(costmap.terms_of, starts, ends, self.params.step_m)

        return costmap, costs
