"""The planner's roadmap: an OMPL PRM over the 2-D workspace, built once per mission, exported
through `PlannerData` into a frozen graph that vmnav searches itself (`astar.Graph`).

OMPL's PRM keeps growing its roadmap inside `solve()`, so vmnav never calls it: it grows the
roadmap to a fixed number of milestones (`growRoadmapPtc` with a milestone-count termination
condition, in the calling thread) from a seeded OMPL RNG, which makes the roadmap a function of
the seed and the map alone. Edges are then checked against the current occupancy map every time
it changes: an edge blocked by a newly observed obstacle drops out of the search graph (and comes
back if a loop closure moves the obstacle off it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from vmnav.services.planner.astar import Graph
from vmnav.shared.distance import edt
from vmnav.shared.geometry import arc_lengths, polyline_length
from vmnav.shared.messages import OccupancyGrid

Cells = tuple[np.ndarray, np.ndarray]  # (flat cell index or -1, inside-the-bounds mask)


class ClearanceMap:
    """Where the vehicle may be: inside the bounds, farther than the clearance from every cell of
    the occupancy grid that is likely occupied and from the bounds themselves. Cells never
    observed count as free.

    The bounds are the operating area: the world beyond them is unknown (a structure the world
    cuts at its edge goes on past it), so a path keeps the clearance from them as from a wall,
    and only the vehicle's and the goal's own surroundings (`segment_free`) may come closer.

    With `reach_m`, the distance to the nearest obstacle is kept only up to it (farther cells
    hold `reach_m`), which is all a clearance up to `reach_m` minus half a cell's diagonal
    needs, and what lets `updated` redo the distance transform only near what changed."""

    def __init__(self, occupancy: OccupancyGrid, occupied_percent: int, clearance_m: float,
                 bounds_m: tuple[float, float, float, float], reach_m: float | None = None,
                 _distance: tuple[np.ndarray, np.ndarray | None] | None = None) -> None:
        self.bounds = bounds_m
        self.origin = np.asarray(occupancy.origin_xy, dtype=float)
        self.res = float(occupancy.resolution_m)
        self.reach_m = reach_m
        if _distance is None:
            obstacle = np.asarray(occupancy.occupancy) >= occupied_percent
            _distance = (obstacle, self._distance(obstacle) if obstacle.any() else None)
        self.obstacle, self.distance = _distance
        self.shape = self.obstacle.shape
        self.clearance_m = float(clearance_m)
        # a cell is blocked when any part of it may lie within the clearance
        threshold = clearance_m + self.res * math.sqrt(0.5)
        if reach_m is not None and threshold >= reach_m:
            raise ValueError(f"a clearance of {clearance_m} m needs distances kept beyond "
                             f"{threshold:.2f} m, not to {reach_m} m")
        if self.distance is not None:
            self.blocked = self.distance <= threshold
        else:
            self.blocked = np.zeros_like(self.obstacle)
        self.blocked |= self._near_bounds(threshold)
        self._occupancy, self._occupied_percent = occupancy, occupied_percent

    def _near_bounds(self, threshold: float) -> np.ndarray:
        """Per cell: its centre lies outside the bounds or within `threshold` of them (the rule
        for walls: any part of the cell may lie within the clearance)."""
        x0, y0, x1, y1 = self.bounds
        rows, cols = self.shape
        cx = self.origin[0] + (np.arange(cols) + 0.5) * self.res
        cy = self.origin[1] + (np.arange(rows) + 0.5) * self.res
        return ((np.minimum(cy - y0, y1 - cy) <= threshold)[:, None]
                | (np.minimum(cx - x0, x1 - cx) <= threshold)[None, :])

    def _inside_margin(self, xy: np.ndarray) -> np.ndarray:
        """Per point (N, 2) off the grid: farther than the clearance inside the bounds."""
        x0, y0, x1, y1 = self.bounds
        c = self.clearance_m
        return ((xy[:, 0] > x0 + c) & (xy[:, 0] < x1 - c)
                & (xy[:, 1] > y0 + c) & (xy[:, 1] < y1 - c))

    def _distance(self, obstacle: np.ndarray) -> np.ndarray:
        """Metres from each cell's centre to the nearest obstacle cell's (at most reach_m)."""
        d = edt(~obstacle) * self.res
        return d if self.reach_m is None else np.minimum(d, self.reach_m)

    def widened(self, clearance_m: float) -> ClearanceMap:
        """The same map with another clearance (the distance transform is shared)."""
        if clearance_m == self.clearance_m:
            return self
        return ClearanceMap(self._occupancy, self._occupied_percent, clearance_m, self.bounds,
                            self.reach_m, _distance=(self.obstacle, self.distance))

    def updated(self, occupancy: OccupancyGrid) -> ClearanceMap:
        """This map for a later `occupancy`, the same in every cell as a map built afresh.

        On the same lattice and extent with a `reach_m`, the distance transform is redone
        only within reach_m of the cells whose obstacle state changed (read from a crop twice
        that wide): beyond them no distance up to reach_m can change, and within them the
        nearest obstacle, when it is within reach_m, lies in the crop. A mission's map changes
        by one keyframe's window at a time, where the transform of the whole grid took a third
        of an in-process mission's time."""
        occ = np.asarray(occupancy.occupancy)
        if (self.reach_m is None or self.distance is None or occ.shape != self.shape
                or tuple(occupancy.origin_xy) != tuple(self.origin)
                or occupancy.resolution_m != self.res):
            return ClearanceMap(occupancy, self._occupied_percent, self.clearance_m,
                                self.bounds, self.reach_m)
        obstacle = occ >= self._occupied_percent
        changed = obstacle != self.obstacle
        rows, cols = np.nonzero(changed.any(axis=1))[0], np.nonzero(changed.any(axis=0))[0]
        if len(rows) == 0:
            return ClearanceMap(occupancy, self._occupied_percent, self.clearance_m,
                                self.bounds, self.reach_m, _distance=(obstacle, self.distance))
        if not obstacle.any():
            return ClearanceMap(occupancy, self._occupied_percent, self.clearance_m,
                                self.bounds, self.reach_m)
        pad = math.ceil(self.reach_m / self.res) + 1
        n_rows, n_cols = self.shape

        def span(lo: int, hi: int, n: int, by: int) -> slice:
            return slice(max(lo - by, 0), min(hi + by, n))

        near = (span(rows[0], rows[-1] + 1, n_rows, pad), span(cols[0], cols[-1] + 1, n_cols, pad))
        crop = (span(near[0].start, near[0].stop, n_rows, pad),
                span(near[1].start, near[1].stop, n_cols, pad))
        part = obstacle[crop]
        d = self._distance(part) if part.any() else np.full(part.shape, self.reach_m)
        distance = self.distance.copy()
        distance[near] = d[near[0].start - crop[0].start: near[0].stop - crop[0].start,
                           near[1].start - crop[1].start: near[1].stop - crop[1].start]
        return ClearanceMap(occupancy, self._occupied_percent, self.clearance_m, self.bounds,
                            self.reach_m, _distance=(obstacle, distance))

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat cell index or -1 outside the grid, inside-the-bounds mask) of points (N, 2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        ij = np.floor((xy - self.origin) / self.res).astype(np.int64)
        rows, cols = self.shape
        inside = (ij[:, 1] >= 0) & (ij[:, 1] < rows) & (ij[:, 0] >= 0) & (ij[:, 0] < cols)
        flat = np.where(inside, ij[:, 1] * cols + ij[:, 0], -1)
        x0, y0, x1, y1 = self.bounds
        in_bounds = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        return flat, in_bounds

    @property
    def lattice(self) -> tuple[float, float, float, int, int]:
        """What `cells` depends on: the grid's origin, cell size and shape."""
        return (float(self.origin[0]), float(self.origin[1]), self.res, *self.shape)

    def free(self, xy: np.ndarray, clearance: bool = True,
             cells: Cells | None = None) -> np.ndarray:
        """Per point: inside the bounds and clear of obstacles (by the clearance, or at all).
        `cells`: what `cells(xy)` gave on a map of the same `lattice` and bounds."""
        flat, in_bounds = self.cells(xy) if cells is None else cells
        grid = (self.blocked if clearance else self.obstacle).reshape(-1)
        on_grid = flat >= 0
        hit = np.zeros(len(flat), dtype=bool)
        hit[on_grid] = grid[flat[on_grid]]
        free = in_bounds & ~hit
        off = ~on_grid & in_bounds
        if clearance and off.any():  # the grid's cells hold the bounds' clearance, not these
            free[off] = self._inside_margin(np.asarray(xy, dtype=float).reshape(-1, 2)[off])
        return free

    @cached_property
    def state_free(self) -> Callable[[Any], bool]:
        """`free` for one point p (p[0], p[1]: an OMPL state), fast enough to be OMPL's state
        validity checker (a mission's roadmap asks it some 750,000 times): plain Python floats
        and nested lists, none of numpy's scalars, which cost several times more per use."""
        x0, y0, x1, y1 = (float(v) for v in self.bounds)
        c = self.clearance_m
        ox, oy, res = float(self.origin[0]), float(self.origin[1]), self.res
        rows, cols = self.shape
        blocked = self.blocked.tolist()
        floor = math.floor

        def free(p: Any) -> bool:
            x, y = p[0], p[1]
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                return False
            i, j = floor((y - oy) / res), floor((x - ox) / res)
            if 0 <= i < rows and 0 <= j < cols:
                return not blocked[i][j]
            return x0 + c < x < x1 - c and y0 + c < y < y1 - c

        return free

    def free_point(self, x: float, y: float) -> bool:
        """`free` for one point."""
        return self.state_free((x, y))

    def segment_free(self, a: np.ndarray, b: np.ndarray, step_m: float,
                     clearance: bool = True, b_clearance: bool = True) -> bool:
        """Is the segment a-b free? With clearance=False, a is the vehicle: it may lie within
        the clearance of a wall it has just seen, so the segment need only miss obstacles near
        a (within the clearance plus a metre) and keeps the clearance beyond. b_clearance=False
        treats b alike (a goal that lies within the clearance of a wall: `near_end`)."""
        pts = samples(a, b, step_m)
        if clearance and b_clearance:
            return bool(self.free(pts).all())
        near = np.zeros(len(pts), dtype=bool)
        if not clearance:
            near |= self.near_end(pts, pts[0])
        if not b_clearance:
            near |= self.near_end(pts, pts[-1])
        return bool(self.free(pts[near], False).all() and self.free(pts[~near]).all())

    def near_end(self, pts: np.ndarray, end: np.ndarray) -> np.ndarray:
        """Per point: within the clearance plus a metre of `end`, where a path that starts or
        ends within the clearance of a wall need only miss obstacles."""
        return np.hypot(*(np.asarray(pts) - end).T) <= self.clearance_m + 1.0


def samples(a: np.ndarray, b: np.ndarray, step_m: float) -> np.ndarray:
    """Points from a to b (both included) no farther apart than step_m."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    n = max(1, math.ceil(float(np.hypot(*(b - a))) / step_m))
    f = np.linspace(0.0, 1.0, n + 1)[:, None]
    return a + f * (b - a)


def edge_samples(starts: np.ndarray, ends: np.ndarray,
                 step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """`samples` of many segments at once: (points (P, 2), the segment of each point (P,)),
    the same floats as `samples` gives one segment at a time (the same operations in the same
    order: np.linspace's k * (1 / n), its last point exactly 1), in a few array passes."""
    a, b = np.asarray(starts, dtype=float).reshape(-1, 2), np.asarray(ends, dtype=float)
    d = b.reshape(-1, 2) - a
    n = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / step_m)).astype(np.int64)
    per = n + 1
    of = np.repeat(np.arange(len(a)), per)
    first = np.cumsum(per) - per
    k = np.arange(len(of)) - np.repeat(first, per)
    f = k * np.repeat(1.0 / n, per)
    f[first + n] = 1.0
    # repeats of 1-D columns, not rows of 2-D arrays gathered by index: half the time on a
    # mission's 760,000 points
    points = np.empty((len(of), 2))
    for c in (0, 1):
        np.multiply(f, np.repeat(d[:, c], per), out=points[:, c])
        points[:, c] += np.repeat(a[:, c], per)
    return points, of


def polyline_samples(path: np.ndarray, step_m: float) -> np.ndarray:
    """Points along the polyline every `step_m` of arc length, plus its vertices."""
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(path) == 1:
        return path
    cum = arc_lengths(path)
    s = np.union1d(np.arange(0.0, cum[-1], step_m), cum)
    return np.column_stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])


def build_prm(clearance: ClearanceMap, milestones: int, neighbors: int, seed: int,
              edge_step_m: float, star: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Grow an OMPL PRM (or PRM*) to `milestones` milestones; (node xy (N, 2), edges (E, 2))."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE)  # re-seeding prints an error that does not apply here
    ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)  # OMPL wants a positive seed
    x0, y0, x1, y1 = clearance.bounds
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, x0)
    bounds.setHigh(0, x1)
    bounds.setLow(1, y0)
    bounds.setHigh(1, y1)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(clearance.state_free)
    si.setStateValidityCheckingResolution(edge_step_m / math.hypot(x1 - x0, y1 - y0))
    si.setup()
    prm = og.PRM(si, star)
    if not star:
        prm.setMaxNearestNeighbors(neighbors)
    prm.setProblemDefinition(ob.ProblemDefinition(si))
    prm.setup()
    prm.growRoadmapPtc(ob.PlannerTerminationCondition(lambda: prm.milestoneCount() >= milestones))
    data = ob.PlannerData(si)
    prm.getPlannerData(data)
    n = data.numVertices()
    xy = np.array([[data.getVertex(i).getState()[0], data.getVertex(i).getState()[1]]
                   for i in range(n)], dtype=float).reshape(-1, 2)
    edges = sorted({(min(i, j), max(i, j)) for i in range(n) for j in data.getEdges(i) if i != j})
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    return xy, np.array(edges, dtype=np.int64).reshape(-1, 2)


@dataclass
class Route:
    """A path through the roadmap: its polyline (first and last points are the query's ends)."""

    points: np.ndarray  # (N, 2)
    length_m: float


class Roadmap:
    """The frozen PRM graph, its edges' validity on the current map, and path queries."""

    def __init__(self, xy: np.ndarray, edges: np.ndarray, edge_step_m: float,
                 connect_neighbors: int) -> None:
        self.xy = np.asarray(xy, dtype=float)
        self.edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        self.step = edge_step_m
        self.k = connect_neighbors
        self.lengths = np.hypot(*(self.xy[self.edges[:, 1]] - self.xy[self.edges[:, 0]]).T)
        self.tree = cKDTree(self.xy)
        # every edge's check points, once: validity on a new map is one lookup per point
        self._points, self._edge_of = edge_samples(self.xy[self.edges[:, 0]],
                                                   self.xy[self.edges[:, 1]], edge_step_m)
        self.valid = np.ones(len(self.edges), dtype=bool)
        self.node_valid = np.ones(len(self.xy), dtype=bool)
        self.map: ClearanceMap | None = None
        self._graph: Graph | None = None
        self._components: np.ndarray | None = None
        # the grid cells of the check points and the nodes, for maps of one lattice and bounds
        self._cells: tuple[Any, Cells, Cells] | None = None

    @property
    def graph(self) -> Graph:
        if self._graph is None:
            self._graph, self._components = self._search_graph()
        return self._graph

    @property
    def components(self) -> np.ndarray:
        self.graph  # noqa: B018 - builds both
        assert self._components is not None
        return self._components

    def update(self, clearance: ClearanceMap) -> int:
        """Check every edge against a new map; return how many edges changed validity."""
        self.map = clearance
        where = (clearance.lattice, clearance.bounds)
        if self._cells is None or self._cells[0] != where:
            self._cells = (where, clearance.cells(self._points), clearance.cells(self.xy))
        ok = clearance.free(self._points, cells=self._cells[1])
        blocked = np.bincount(self._edge_of[~ok], minlength=len(self.edges)) > 0
        valid = ~blocked
        self.node_valid = clearance.free(self.xy, cells=self._cells[2])
        changed = int((valid != self.valid).sum())
        if changed or self._graph is None:
            self.valid = valid
            self._graph = None
        return changed

    def _search_graph(self) -> tuple[Graph, np.ndarray]:
        e = self.edges[self.valid]
        w = self.lengths[self.valid]
        n = len(self.xy)
        m = sparse.coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                       np.concatenate([e[:, 1], e[:, 0]]))),
                              shape=(n, n)).tocsr()
        m.sort_indices()
        _, labels = sparse.csgraph.connected_components(m, directed=False)
        return Graph(self.xy, m.indptr, m.indices, m.data), labels

    def links(self, p: np.ndarray, clearance: bool = True) -> dict[int, float]:
        """Roadmap nodes a straight, free segment joins to point p, with the segment lengths.
        With clearance=False the segment need only miss obstacles (the vehicle's own position may
        lie within the clearance of a wall it has just seen)."""
        assert self.map is not None, "update() the roadmap with a map first"
        k = min(self.k, len(self.xy))
        dist, idx = self.tree.query(np.asarray(p, dtype=float), k=k)
        out: dict[int, float] = {}
        for d, i in zip(np.atleast_1d(dist), np.atleast_1d(idx), strict=True):
            i = int(i)
            if self.node_valid[i] and self.map.segment_free(p, self.xy[i], self.step, clearance):
                out[i] = float(d)
        return out

    def shortest(self, p: np.ndarray, q: np.ndarray, p_clearance: bool = True,
                 q_clearance: bool = True) -> Route | None:
        """The shortest path from p to q through the roadmap (or straight, when that is free).
        p_clearance / q_clearance False: that end may lie within the clearance of a wall
        (`ClearanceMap.segment_free`)."""
        assert self.map is not None, "update() the roadmap with a map first"
        p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        direct = float(np.hypot(*(q - p)))
        if self.map.segment_free(p, q, self.step, p_clearance, q_clearance):
            return Route(np.array([p, q]), direct)
        src = self.links(p, p_clearance)
        dst = self.links(q, q_clearance)
        if not src or not dst:
            return None
        found = self.graph.search(src, dst, (float(q[0]), float(q[1])))
        if found is None:
            return None
        nodes, cost = found
        return self._joined_ahead(np.vstack([p, self.xy[nodes], q]), cost, p_clearance)

    def _joined_ahead(self, points: np.ndarray, cost: float, p_clearance: bool) -> Route:
        """The route from p joined at the farthest of its vertices that p reaches straight.

        p links only to its `connect_neighbors` nearest milestones, so a route may leave to one
        of them and come back past p (out of a gap's mouth to a milestone behind the vehicle,
        then through the gap): 25 m along such a route, the place a shortest-distance action
        aims for lay beside the vehicle at every replan, and it never went through."""
        assert self.map is not None
        for j in range(len(points) - 2, 1, -1):  # the milestones after the first (q: checked)
            if self.map.segment_free(points[0], points[j], self.step, p_clearance):
                kept = np.vstack([points[:1], points[j:]])
                return Route(kept, polyline_length(kept))
        return Route(points, cost)
