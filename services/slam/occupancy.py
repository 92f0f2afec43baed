"""A globally deformable occupancy map (Ho et al., "Virtual occupancy grid map for submap-based
pose graph SLAM and planning in 3D environments", IROS 2018, as the paper uses it).

Every keyframe keeps its own submap: the cells its sonar saw free and occupied, in the keyframe's
frame. The global log-odds grid is the sum of the submaps placed at their keyframes' current
poses, so when loop closures move keyframes the map moves with them (`move`: log-odds add
up, so a submap moves by taking it back at its old pose and adding it at its new one).

A loop closure can move hundreds of submaps at once, each placement a fraction of a millisecond:
with a budget (`move(..., budget=N)`), a move that needs more than N placements is queued
instead, and `work` does N of them per call (SLAM: one call per tick between keyframes), so
that no tick of the lockstep carries the whole map. The grid is read only when it is published,
which is after the queue is done (`pending`), never half moved.
"""

from __future__ import annotations

import math
from collections import deque

import numba
import numpy as np

from vmnav.shared.messages import OccupancyGrid


@numba.njit(cache=True, nogil=True)
def _place_kernel(log_odds: np.ndarray, seen: np.ndarray, mark: np.ndarray, rows: int, cols: int,
                  pose: np.ndarray, origin: np.ndarray, res: float, free: np.ndarray,
                  hits: np.ndarray, hit: float, miss: float, sign: float
                  ) -> tuple[int, int, int, int]:
    """Add one submap's votes to the flat grid: each cell it covers once, hit over free.
    Returns the rows and columns it touched, [r0, r1) x [c0, c1) (empty: r0 >= r1).

    `mark` is a zeroed int8 scratch grid, left zeroed. One pass over the points in compiled
    code: a loop closure moves hundreds of submaps of ~20k points each, and the same steps in
    numpy took ~0.8 ms per placement."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    tx, ty, ox, oy = pose[0], pose[1], origin[0], origin[1]
    votes = (np.float32(sign * hit), np.float32(-sign * miss))
    cells = np.empty(len(free) + len(hits), np.int64)
    n = 0
    r0, r1, c0, c1 = rows, 0, cols, 0
    for points, vote in ((hits, 2), (free, 1)):
        for k in range(len(points)):
            px, py = float(points[k, 0]), float(points[k, 1])
            i = int(math.floor((px * s + py * c + ty - oy) / res))
            j = int(math.floor((px * c - py * s + tx - ox) / res))
            if i < 0 or i >= rows or j < 0 or j >= cols:
                continue
            cell = i * cols + j
            if mark[cell] == 0:
                mark[cell] = vote
                cells[n] = cell
                n += 1
                r0, r1, c0, c1 = min(r0, i), max(r1, i + 1), min(c0, j), max(c1, j + 1)
    for k in range(n):
        cell = cells[k]
        log_odds[cell] += votes[0] if mark[cell] == 2 else votes[1]
        mark[cell] = 0
        if sign > 0:
            seen[cell] = True
    return r0, r1, c0, c1


class DeformableOccupancy:
    def __init__(self, bounds_m: tuple[float, float, float, float], resolution_m: float,
                 hit: float, miss: float, clamp: float) -> None:
        x0, y0, x1, y1 = bounds_m
        self.origin = np.array([x0, y0], dtype=np.float64)
        self.res = resolution_m
        self.shape = (int(math.ceil((y1 - y0) / resolution_m)),
                      int(math.ceil((x1 - x0) / resolution_m)))
        self.hit, self.miss, self.clamp = hit, miss, clamp
        self.log_odds = np.zeros(self.shape, np.float32)
        self.seen = np.zeros(self.shape, bool)
        self._scratch = np.zeros(self.shape[0] * self.shape[1], np.int8)
        self.submaps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.placed: dict[int, tuple[float, float, float]] = {}  # where each submap lies now
        # a fixed layer under the submaps: a prior exploration's map, which a mission does not
        # deform (the prior's keyframes carry no submaps of their own)
        self.base_log_odds = np.zeros(self.shape, np.float32)
        self.base_seen = np.zeros(self.shape, bool)
        self._base_laid = False
        # what the messages so far add up to (percent, -1 unseen), and messages since a whole one
        self._published = np.full(self.shape, -1, np.int8)
        self._since_whole: int | None = None
        # the cells changed since the last `update` ([r0, r1) x [c0, c1)), and the observed ones
        self._dirty = (0, self.shape[0], 0, self.shape[1])
        self._seen_box = (self.shape[0], 0, self.shape[1], 0)
        # placements a move left for later (`work`): (key, pose, sign), or None for "lay the
        # grid afresh from the base layer"; `placed` already says where each submap will lie
        self._queue: deque[tuple[int, tuple[float, float, float], float] | None] = deque()

    def set_base(self, grid: OccupancyGrid) -> None:
        """Lay a recorded occupancy grid (percent, -1 unknown) under the submaps, once."""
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
        if self._base_laid:
            raise ValueError("a prior's occupancy map is laid once, before the first keyframe")
        self._base_laid = True
        self.base_log_odds[rows, cols] = lo
        self.base_seen[rows, cols] = seen
        # only the window: passes over the whole grid (4.6 M cells at 0.2 m on the marina),
        # each touching fresh pages, took a tenth of an in-process mission's start-up
        self.log_odds[rows, cols] += lo
        self.seen[rows, cols] |= seen
        self._touch(0, self.shape[0], 0, self.shape[1])

    def _place(self, pose: tuple[float, float, float], free: np.ndarray, hits: np.ndarray,
               sign: float = 1.0) -> None:
        """Add a submap's votes at `pose` (sign -1: take them back; log-odds add up, so a
        submap moves exactly by taking it back at its old pose and adding it at its new one).

        A submap votes once per cell, and a cell it both saw free and hit counts as hit."""
        self._touch(*_place_kernel(self.log_odds.reshape(-1), self.seen.reshape(-1),
                                   self._scratch, self.shape[0], self.shape[1],
                                   np.asarray(pose, dtype=np.float64), self.origin,
                                   float(self.res), free, hits, float(self.hit),
                                   float(self.miss), float(sign)))

    def _touch(self, r0: int, r1: int, c0: int, c1: int) -> None:
        """Cells [r0, r1) x [c0, c1) may have changed."""
        if r0 >= r1:
            return
        d = self._dirty
        self._dirty = (min(d[0], r0), max(d[1], r1), min(d[2], c0), max(d[3], c1))

    def add(self, key: int, pose: tuple[float, float, float], free: np.ndarray,
            hits: np.ndarray) -> None:
        """Keep keyframe `key`'s submap and place it at `pose`."""
        self.submaps[key] = (self._thin(free), self._thin(hits))
        if self._queue:  # after the placements waiting, not among the submaps half moved
            self._queue.append((key, pose, 1.0))
        else:
            self._place(pose, *self.submaps[key])
        self.placed[key] = pose

    def _thin(self, local: np.ndarray) -> np.ndarray:
        """One point per grid-sized cell of the keyframe's own frame: the scans gathered into a
        keyframe overlap, and each move places every point again."""
        if len(local) == 0:
            return local.astype(np.float32).reshape(0, 2)
        ij = np.floor(local / self.res).astype(np.int64)
        # the distinct cells, marked in a raster of the points' extent (a sonar fan: linear
        # in the points where a sort was not); ordered as sorted (row, col) keys with the
        # columns as unsigned 32-bit numbers, the order this had when it sorted them
        lo = ij.min(axis=0)
        span = ij.max(axis=0) - lo + 1
        mark = np.zeros(int(span[0]) * int(span[1]), bool)
        mark[(ij[:, 0] - lo[0]) * span[1] + (ij[:, 1] - lo[1])] = True
        flat = np.flatnonzero(mark)
        rows, cols = flat // span[1] + lo[0], flat % span[1] + lo[1]
        order = np.lexsort((cols < 0, rows))  # within a row: columns >= 0, then < 0
        cells = np.column_stack([rows[order], cols[order]])
        return ((cells + 0.5) * self.res).astype(np.float32)

    def move(self, poses: dict[int, tuple[float, float, float]], tolerance_m: float,
             tolerance_rad: float, budget: int = 0) -> int:
        """Move the submaps whose keyframes moved more than the tolerances since they were
        placed (far cheaper than placing every submap again when a loop closure moves a part of
        the trajectory); returns how many moved. When most of them move, the grid is laid
        afresh instead (one placement per submap rather than two per moved one). Cells that
        only the moved submaps saw keep their `seen` mark.

        `budget` > 0: a move of more placements than that is queued for `work` (and so is
        every `add` until the queue is done); placements still queued from an earlier move are
        done first."""
        self.finish()
        moving = []
        for key in sorted(self.submaps):
            old, new = self.placed[key], poses[key]
            turn = abs((new[2] - old[2] + math.pi) % (2 * math.pi) - math.pi)
            # a turn moves the far end of a 30 m scan by range x angle
            if math.hypot(new[0] - old[0], new[1] - old[1]) + 30.0 * turn > tolerance_m or (
                    turn > tolerance_rad):
                moving.append(key)
        if 2 * len(moving) > len(self.submaps):
            for key in moving:
                self.placed[key] = poses[key]
            self._queue.append(None)
            self._queue.extend((key, self.placed[key], 1.0) for key in sorted(self.submaps))
        else:
            for key in moving:
                self._queue.append((key, self.placed[key], -1.0))
                self._queue.append((key, poses[key], 1.0))
                self.placed[key] = poses[key]
        if budget <= 0 or len(self._queue) <= budget:
            self.finish()
        return len(moving)

    @property
    def queued(self) -> int:
        """Placements a move left for `work` (laying the grid afresh counts as one)."""
        return len(self._queue)

    @property
    def pending(self) -> bool:
        """Whether placements of a move wait in the queue (the grid is half moved)."""
        return bool(self._queue)

    def work(self, budget: int) -> bool:
        """Up to `budget` queued placements (laying the grid afresh counts as one); False when
        none were queued."""
        if not self._queue:
            return False
        for _ in range(budget):
            if not self._queue:
                break
            op = self._queue.popleft()
            if op is None:
                self.log_odds[:] = self.base_log_odds
                self._touch(0, self.shape[0], 0, self.shape[1])
            else:
                key, pose, sign = op
                self._place(pose, *self.submaps[key], sign=sign)
        return True

    def finish(self) -> None:
        """Every queued placement."""
        self.work(len(self._queue))

    def message(self, stamp_ns: int) -> OccupancyGrid:
        """The observed part of the grid, as occupancy percent (-1: never observed)."""
        window = self._observed()
        if window is None:
            return self._grid(stamp_ns, 0, 0, np.zeros((0, 0), np.int8))
        r0, c0, percent = window
        return self._grid(stamp_ns, r0, c0, percent)

    def update(self, stamp_ns: int, whole_every: int) -> tuple[bool, OccupancyGrid]:
        """What to publish at a keyframe: (True, `message`) at the first keyframe and every
        `whole_every`-th one; else (False, the smallest window holding every cell changed
        since the last publication, its unchanged cells -1; empty when none changed).
        Patching the previous messages with it gives `message` exactly
        (`OccupancyGrid.patched`): the observed part only grows, so a newly seen cell is a
        changed one, and a changed cell is never -1. A loop closure that moves most submaps
        changes cells all over the grid: its window is the grid's size, but mostly -1, which
        compresses like the cells it changed. Placements still queued (`pending`) are not
        in it yet: their cells go out in the update after `work` has done them."""
        window = self._observed_update()
        empty = np.zeros((0, 0), np.int8)
        if window is None:
            whole = self._since_whole is None
            self._since_whole = 0 if whole else self._since_whole + 1
            return whole, self._grid(stamp_ns, 0, 0, empty)
        r0, c0, percent, changed = window
        due = self._since_whole is None or self._since_whole + 1 >= whole_every
        ch_rows, ch_cols = np.nonzero(changed.any(axis=1))[0], np.nonzero(changed.any(axis=0))[0]
        if not due and len(ch_rows) == 0:
            self._since_whole += 1
            return False, self._grid(stamp_ns, 0, 0, empty)
        if not due:
            a, b = int(ch_rows[0]), int(ch_rows[-1]) + 1
            c, d = int(ch_cols[0]), int(ch_cols[-1]) + 1
            cells = percent[a:b, c:d].copy()
            cells[~changed[a:b, c:d]] = -1
            self._since_whole += 1
            return False, self._grid(stamp_ns, r0 + a, c0 + c, cells)
        self._since_whole = 0
        return True, self._grid(stamp_ns, r0, c0, percent)

    def _observed_update(self) -> tuple[int, int, np.ndarray, np.ndarray] | None:
        """`_observed` (the observed window and its percent), and which of its cells changed
        since the last call, from the cells changed since (`_dirty`) alone: the others keep
        their log-odds and their mark, so their percent is the one published."""
        d0, d1, e0, e1 = self._dirty
        self._dirty = (self.shape[0], 0, self.shape[1], 0)
        if d0 < d1:
            seen = self.seen[d0:d1, e0:e1]
            rows, cols = np.nonzero(seen.any(axis=1))[0], np.nonzero(seen.any(axis=0))[0]
            if len(rows):
                b = self._seen_box
                self._seen_box = (min(b[0], d0 + int(rows[0])), max(b[1], d0 + int(rows[-1]) + 1),
                                  min(b[2], e0 + int(cols[0])), max(b[3], e0 + int(cols[-1]) + 1))
        r0, r1, c0, c1 = self._seen_box
        if r0 >= r1:
            return None
        changed = np.zeros((r1 - r0, c1 - c0), bool)
        if d0 < d1:  # the changed cells, within the observed window
            a0, a1, b0, b1 = max(d0, r0), min(d1, r1), max(e0, c0), min(e1, c1)
            if a0 < a1 and b0 < b1:
                lo = np.clip(self.log_odds[a0:a1, b0:b1], -self.clamp, self.clamp)
                percent = np.rint(100.0 / (1.0 + np.exp(-lo))).astype(np.int8)
                percent[~self.seen[a0:a1, b0:b1]] = -1
                part = self._published[a0:a1, b0:b1]
                changed[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = percent != part
                part[...] = percent
        return r0, c0, self._published[r0:r1, c0:c1].copy(), changed

    def _observed(self) -> tuple[int, int, np.ndarray] | None:
        """The bounding window of the observed cells: its first row and column and its cells
        as occupancy percent (-1: never observed); None before anything was observed."""
        rows = np.nonzero(self.seen.any(axis=1))[0]
        cols = np.nonzero(self.seen.any(axis=0))[0]
        if len(rows) == 0:
            return None
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        lo = np.clip(self.log_odds[r0:r1, c0:c1], -self.clamp, self.clamp)
        percent = np.rint(100.0 / (1.0 + np.exp(-lo))).astype(np.int8)
        percent[~self.seen[r0:r1, c0:c1]] = -1
        return r0, c0, percent

    def _grid(self, stamp_ns: int, r0: int, c0: int, cells: np.ndarray) -> OccupancyGrid:
        """`cells` as a message, its first cell at row `r0`, column `c0` of the whole grid."""
        if cells.size == 0:
            return OccupancyGrid(stamp_ns, tuple(self.origin), self.res, cells)
        origin = (float(self.origin[0] + c0 * self.res), float(self.origin[1] + r0 * self.res))
        return OccupancyGrid(stamp_ns, origin, self.res, cells)
