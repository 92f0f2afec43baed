"""A globally deformable occupancy map (Ho et al., "Virtual occupancy grid map for submap-based
pose graph SLAM and planning in 3D environments", IROS 2018, as the paper uses it).

Every keyframe keeps its own submap: the cells its sonar saw free and occupied, in the keyframe's
frame. The global log-odds grid is the sum of the submaps placed at their keyframes' current
poses, so when loop closures move keyframes the map moves with them (`rebuild`).
"""

from __future__ import annotations

import math

import numpy as np

from vmnav.shared.messages import OccupancyGrid


class DeformableOccupancy:
    def __init__(self, bounds_m: tuple[float, float, float, float], resolution_m: float,
                 hit: float, miss: float, clamp: float) -> None:
        x0, y0, x1, y1 = bounds_m
        self.origin = np.array([x0, y0])
        self.res = resolution_m
        self.shape = (int(math.ceil((y1 - y0) / resolution_m)),
                      int(math.ceil((x1 - x0) / resolution_m)))
        self.hit, self.miss, self.clamp = hit, miss, clamp
        self.log_odds = np.zeros(self.shape, np.float32)
        self.seen = np.zeros(self.shape, bool)
        self.submaps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # a fixed layer under the submaps: a prior exploration's map, which a mission does not
        # deform (the prior's keyframes carry no submaps of their own)
        self.base_log_odds = np.zeros(self.shape, np.float32)
        self.base_seen = np.zeros(self.shape, bool)

    def set_base(self, grid: OccupancyGrid) -> None:
        """Lay a recorded occupancy grid (percent, -1 unknown) under the submaps."""
        occ = np.asarray(grid.occupancy)
        if abs(grid.resolution_m - self.res) > 1e-9:
            raise ValueError(f"prior occupancy resolution {grid.resolution_m} m differs from "
                             f"{self.res} m")
        off = np.rint((np.asarray(grid.origin_xy) - self.origin) / self.res).astype(int)
        c0, r0 = int(off[0]), int(off[1])
        rows = slice(max(r0, 0), min(r0 + occ.shape[0], self.shape[0]))
        cols = slice(max(c0, 0), min(c0 + occ.shape[1], self.shape[1]))
        part = occ[rows.start - r0: rows.stop - r0, cols.start - c0: cols.stop - c0]
        seen = part >= 0
        p = np.clip(part.astype(np.float32) / 100.0, 0.01, 0.99)
        lo = np.where(seen, np.log(p / (1.0 - p)), 0.0).astype(np.float32)
        self.base_log_odds[:] = 0.0
        self.base_seen[:] = False
        self.base_log_odds[rows, cols] = lo
        self.base_seen[rows, cols] = seen
        self.log_odds += self.base_log_odds
        self.seen |= self.base_seen

    def _cells(self, pose: tuple[float, float, float], local: np.ndarray) -> np.ndarray:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        world = local @ np.array([[c, s], [-s, c]]) + np.array(pose[:2])
        ij = np.floor((world - self.origin) / self.res).astype(np.int64)[:, ::-1]  # (row, col)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] >= 0) & (
            ij[:, 1] < self.shape[1])
        flat = ij[ok, 0] * self.shape[1] + ij[ok, 1]
        return np.unique(flat)  # a scan votes once per cell

    def _place(self, pose: tuple[float, float, float], free: np.ndarray, hits: np.ndarray) -> None:
        grid, seen = self.log_odds.reshape(-1), self.seen.reshape(-1)
        free_cells = self._cells(pose, free)
        hit_cells = self._cells(pose, hits)
        free_cells = np.setdiff1d(free_cells, hit_cells, assume_unique=True)
        grid[free_cells] -= self.miss
        grid[hit_cells] += self.hit
        seen[free_cells] = True
        seen[hit_cells] = True

    def add(self, key: int, pose: tuple[float, float, float], free: np.ndarray,
            hits: np.ndarray) -> None:
        """Keep keyframe `key`'s submap and place it at `pose`."""
        self.submaps[key] = (self._thin(free), self._thin(hits))
        self._place(pose, *self.submaps[key])

    def _thin(self, local: np.ndarray) -> np.ndarray:
        """One point per grid-sized cell of the keyframe's own frame: the scans gathered into a
        keyframe overlap, and each rebuild places every point again."""
        if len(local) == 0:
            return local.astype(np.float32).reshape(0, 2)
        ij = np.floor(local / self.res).astype(np.int64)
        key = np.unique((ij[:, 0] << 32) + (ij[:, 1] & 0xFFFFFFFF))  # 1-D keys: a fast unique
        cells = np.column_stack([key >> 32, (key & 0xFFFFFFFF).astype(np.int32)])
        return ((cells + 0.5) * self.res).astype(np.float32)

    def rebuild(self, poses: dict[int, tuple[float, float, float]]) -> None:
        """Place every submap again at its keyframe's current pose."""
        self.log_odds[:] = self.base_log_odds
        self.seen[:] = self.base_seen
        for key in sorted(self.submaps):
            self._place(poses[key], *self.submaps[key])

    def message(self, stamp_ns: int) -> OccupancyGrid:
        """The observed part of the grid, as occupancy percent (-1: never observed)."""
        rows = np.nonzero(self.seen.any(axis=1))[0]
        cols = np.nonzero(self.seen.any(axis=0))[0]
        if len(rows) == 0:
            return OccupancyGrid(stamp_ns, tuple(self.origin), self.res, np.zeros((0, 0), np.int8))
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        lo = np.clip(self.log_odds[r0:r1, c0:c1], -self.clamp, self.clamp)
        percent = np.rint(100.0 / (1.0 + np.exp(-lo))).astype(np.int8)
        percent[~self.seen[r0:r1, c0:c1]] = -1
        origin = (float(self.origin[0] + c0 * self.res), float(self.origin[1] + r0 * self.res))
        return OccupancyGrid(stamp_ns, origin, self.res, percent)
