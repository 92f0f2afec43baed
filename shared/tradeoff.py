"""The trade-off each goal of a world poses: how much open water the shortest path crosses, and how
much longer a route is that keeps structures in sonar range.

Both are shortest paths on a grid of 1 m cells over the world's bounds (cell centres at
x_min + 0.5 + i, y_min + 0.5 + j), 16-connected (the 8 neighbours and the 8 knight moves, each
weighted by its Euclidean length), found with Dijkstra (scipy.sparse.csgraph):

* a cell is **free** when its centre is farther than `clearance_m` (the planner's
  `planner.clearance_m`) from every structure; an edge is usable when both its cells are free and,
  for a knight move, both cells its segment crosses are free too;
* a cell is **open water** when its centre is farther than `sonar_range_m` (the sonar's
  `sim.sonar.range_max_m`) from every structure: from there the sonar can see nothing at all;
* the **band** is the free cells within `sonar_range_m` of a structure (distance from the cell
  centre to the nearest structure boundary <= sonar_range_m);
* the **shortest path** runs from the start's cell to the goal's cell over free cells; its
  **open-water share** is the share of its length over open water (each edge counts as half in
  each of its two cells);
* the **following route** is the shortest path over band cells only, and the **ratio** is its
  length over the shortest path's.

A grid path is at most about 3 % longer than the straight line it stands for (16-connected moves
leave no heading more than 13 deg from one of theirs). The start and the goals must be free and
within sonar range of a structure (an operator launches from, and goes to, something); otherwise
`TradeoffError` says which.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from shapely import STRtree, points

from vmnav.shared.errors import VmnavError
from vmnav.shared.geometry import segment_lengths
from vmnav.shared.world import XY, World

CELL_M = 1.0
# (di, dj) of the 16-connected neighbourhood, one of each opposite pair (the graph is undirected)
_MOVES = ((1, 0), (0, 1), (1, 1), (1, -1), (1, 2), (2, 1), (2, -1), (1, -2))


class TradeoffError(VmnavError):
    """A world's start or goal is not where the trade-off can be computed."""


@dataclass(frozen=True)
class GoalTradeoff:
    shortest_m: float
    open_water_share: float
    following_m: float
    shortest_path: np.ndarray  # (N, 2) cell centres, start to goal
    following_path: np.ndarray

    @property
    def ratio(self) -> float:
        return self.following_m / self.shortest_m


@dataclass(frozen=True)
class Grid:
    """Distance from every cell centre to the nearest structure, on the world's 1 m grid."""

    x0: float
    y0: float
    distance_m: np.ndarray  # (nx, ny)

    def cell(self, xy: XY) -> tuple[int, int]:
        nx, ny = self.distance_m.shape
        i = min(max(int(math.floor((xy[0] - self.x0) / CELL_M)), 0), nx - 1)
        j = min(max(int(math.floor((xy[1] - self.y0) / CELL_M)), 0), ny - 1)
        return i, j

    def centres(self, flat: np.ndarray) -> np.ndarray:
        """(N, 2) centres of flat cell indices."""
        i, j = np.unravel_index(flat, self.distance_m.shape)
        return np.column_stack([self.x0 + (i + 0.5) * CELL_M, self.y0 + (j + 0.5) * CELL_M])


def distance_grid(world: World) -> Grid:
    x0, y0, x1, y1 = world.bounds_m
    nx, ny = int(math.ceil((x1 - x0) / CELL_M)), int(math.ceil((y1 - y0) / CELL_M))
    xs, ys = np.meshgrid(x0 + (np.arange(nx) + 0.5) * CELL_M, y0 + (np.arange(ny) + 0.5) * CELL_M,
                         indexing="ij")
    centres = points(xs.ravel(), ys.ravel())
    shapes = world.shapes()
    _, dist = STRtree(shapes).query_nearest(centres, return_distance=True, all_matches=False)
    return Grid(x0, y0, dist.reshape(nx, ny))


def _graph(allowed: np.ndarray) -> coo_matrix:
    """The 16-connected graph of the allowed cells, edges weighted by length."""
    nx, ny = allowed.shape
    index = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for di, dj in _MOVES:
        # cells (i, j) and (i + di, j + dj), both inside the grid
        a = (slice(0, nx - di), slice(max(0, -dj), ny - max(0, dj)))
        b = (slice(di, nx), slice(max(0, dj), ny + min(0, dj)))
        ok = allowed[a] & allowed[b]
        if abs(dj) == 2:  # a knight move crosses the two cells beside its segment
            ok &= allowed[_shift(a, 0, dj // 2)] & allowed[_shift(a, 1, dj // 2)]
        elif di == 2:
            ok &= allowed[_shift(a, 1, 0)] & allowed[_shift(a, 1, dj)]
        rows.append(index[a][ok])
        cols.append(index[b][ok])
        weights.append(np.full(int(ok.sum()), math.hypot(di, dj) * CELL_M))
    n = nx * ny
    return coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n))


def _shift(window: tuple[slice, slice], di: int, dj: int) -> tuple[slice, slice]:
    return (slice(window[0].start + di, window[0].stop + di),
            slice(window[1].start + dj, window[1].stop + dj))


def _path(pred: np.ndarray, source: int, target: int) -> list[int]:
    path = [target]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def tradeoffs(world: World, sonar_range_m: float, clearance_m: float) -> list[GoalTradeoff]:
    """The trade-off of each goal (goal 1 first); see the module docstring for the definitions."""
    grid = distance_grid(world)
    free = grid.distance_m > clearance_m
    band = free & (grid.distance_m <= sonar_range_m)
    start = (world.start.x_m, world.start.y_m)
    named = [("start", start)] + [(f"goal {k}", g) for k, g in enumerate(world.goals, 1)]
    for what, xy in named:
        if not free[grid.cell(xy)]:
            raise TradeoffError(f"world {world.name}: {what} {xy} lies within the clearance "
                                f"({clearance_m:g} m) of a structure")
        if not band[grid.cell(xy)]:
            raise TradeoffError(f"world {world.name}: {what} {xy} lies out of sonar range "
                                f"({sonar_range_m:g} m) of every structure")
    shape = grid.distance_m.shape
    s = int(np.ravel_multi_index(grid.cell(start), shape))
    goals = [int(np.ravel_multi_index(grid.cell(g), shape)) for g in world.goals]
    open_water = (grid.distance_m > sonar_range_m).ravel()
    dist_free, pred_free = dijkstra(_graph(free), directed=False, indices=s,
                                    return_predecessors=True)
    dist_band, pred_band = dijkstra(_graph(band), directed=False, indices=s,
                                    return_predecessors=True)
    out = []
    for (what, xy), g in zip(named[1:], goals, strict=True):
        for dist, route in ((dist_free, "path"), (dist_band, "structure-following route")):
            if not math.isfinite(dist[g]):
                raise TradeoffError(f"world {world.name}: no {route} from the start to {what} {xy}")
        cells = np.array(_path(pred_free, s, g))
        seg = segment_lengths(grid.centres(cells))
        weight = 0.5 * (open_water[cells[:-1]].astype(float) + open_water[cells[1:]])
        out.append(GoalTradeoff(float(dist_free[g]), float((seg * weight).sum() / seg.sum()),
                                float(dist_band[g]), grid.centres(cells),
                                grid.centres(np.array(_path(pred_band, s, g)))))
    return out
