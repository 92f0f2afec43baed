"""Utility of a candidate path on the virtual map (paper Eq. 7):

    U(X) = - sum over the virtual-map cells X crosses of log det Sigma_v  -  alpha * length(X)

A path crosses a cell when one of its samples (every `step_m` of arc length, and its vertices)
falls in it; each cell counts once per path. Cells outside the virtual map are not counted.
All candidates of a replan are sampled and looked up in one pass (`terms_of`): the vertices in
numpy, the samples in compiled code (`_terms_kernel`), with the same arithmetic as the numpy
reference (`CostMap.crossed`), so both give the same cells and the same sums, bit for bit.

`vm-rel` counts each crossed cell relative to the best observed cell of the map, L_min:

    U_rel(X) = - sum over crossed cells of (log det Sigma_v - L_min)  -  alpha * length(X)

so that no cell cost is negative and length is never a reward (issue 12: on a well-localised map
the paper's sum rewards every extra cell). An unobserved cell holds the prior, the map's worst
value, so L_min over all cells is L_min over the observed ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from vmnav.shared.messages import VirtualMap


@dataclass(frozen=True)
class Terms:
    uncertainty: float  # sum of log det over the crossed cells (vm-rel: minus L_min each)
    length_m: float
    cells: int


def samples_of(paths: Sequence[np.ndarray], step_m: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points along every polyline, every `step_m` of its arc length, and its vertices: (points
    (N, 2), index of the path of each point, length of each path)."""
    x, y, pid, total = _samples_xy(paths, step_m)
    return np.column_stack([x, y]), pid, total


def _samples_xy(paths: Sequence[np.ndarray], step_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    x, y, pid, total, _ = _samples(paths, step_m, headings=False)
    return x, y, pid, total


def samples_with_headings(paths: Sequence[np.ndarray], step_m: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                     np.ndarray]:
    """As `_samples_xy`, and the heading (rad, `map`) each sample travels in: its segment's;
    a vertex takes the segment that leaves it (a path's last vertex, the one that reaches it)."""
    x, y, pid, total, heading = _samples(paths, step_m, headings=True)
    assert heading is not None
    return x, y, pid, total, heading


def _vertices(paths: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """The paths' vertices concatenated, and what sampling them needs: (x, y, each vertex's
    path, its arc length within its path, each segment's length (0 between two paths), each
    path's first vertex, vertex count, length, and the offset that keeps the paths apart in one
    sorted array of arc lengths)."""
    verts = [np.asarray(p, dtype=float).reshape(-1, 2) for p in paths]
    counts = np.array([len(v) for v in verts], dtype=np.int64)
    V = np.concatenate(verts) if verts else np.zeros((0, 2))
    vx, vy = V[:, 0].copy(), V[:, 1].copy()
    pid_v = np.repeat(np.arange(len(verts)), counts)
    seg = np.hypot(np.diff(vx), np.diff(vy))
    seg[pid_v[1:] != pid_v[:-1]] = 0.0  # no segment between two paths
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    cum -= np.repeat(cum[first], counts)  # arc length within each path
    total = cum[first + counts - 1]
    offset = np.cumsum(total + 1.0) - (total + 1.0)
    return vx, vy, pid_v, cum, seg, first, counts, total, offset


def _samples(paths: Sequence[np.ndarray], step_m: float, headings: bool
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    vx, vy, pid_v, cum, seg, first, counts, total, offset = _vertices(paths)
    n = np.ceil(total / step_m).astype(np.int64)
    pid_s = np.repeat(np.arange(len(counts)), n)
    s = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) * step_m
    # the segment of each sample: its path's last vertex at or before it, never the last vertex
    j = np.searchsorted(cum + np.repeat(offset, counts), s + offset[pid_s], side="right") - 1
    lo = first[pid_s]
    hi = lo + counts[pid_s] - 1
    j = np.clip(j, lo, np.maximum(hi - 1, lo))
    nxt = np.minimum(j + 1, hi)
    c0 = cum[j]
    dc = cum[nxt] - c0
    f = np.divide(s - c0, dc, out=np.zeros_like(dc), where=dc > 0)
    x0, y0 = vx[j], vy[j]
    x = np.concatenate([x0 + f * (vx[nxt] - x0), vx])
    y = np.concatenate([y0 + f * (vy[nxt] - y0), vy])
    heading = None
    if headings:
        # each vertex's outgoing segment; a path's last vertex (and a one-vertex path) keeps
        # the segment before it (0 when it has none)
        out = np.zeros(len(vx))
        if len(vx) > 1:
            out[:-1] = np.arctan2(np.diff(vy), np.diff(vx))
            # a repeated vertex (a segment of no length) keeps the heading it arrived in
            moving = np.concatenate([seg > 0, [False]])
            moving[first] |= True  # a path's first vertex starts afresh
            out = out[np.maximum.accumulate(np.where(moving, np.arange(len(vx)), 0))]
        last = first + counts - 1
        multi = counts > 1
        out[last[multi]] = out[last[multi] - 1]
        out[last[~multi]] = 0.0
        heading = np.concatenate([out[j], out])
    return x, y, np.concatenate([pid_s, pid_v]), total, heading


def grid_cells(x: np.ndarray, y: np.ndarray, origin: np.ndarray, res: float,
               shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Which points fall inside a grid of this origin, cell size and (rows, cols), and the
    flat (row-major) cell of each of those."""
    col = np.floor((x - origin[0]) / res).astype(np.int64)
    row = np.floor((y - origin[1]) / res).astype(np.int64)
    rows, cols = shape
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    return inside, row[inside] * cols + col[inside]


@numba.njit(cache=True, nogil=True)
def _terms_kernel(vx: np.ndarray, vy: np.ndarray, cum: np.ndarray, first: np.ndarray,
                  counts: np.ndarray, n: np.ndarray, offset: np.ndarray, step: float,
                  ox: float, oy: float, res: float, rows: int, cols: int, logdet: np.ndarray,
                  lmin: float, relative: bool, mark: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per path: the sum of the cost of the cells it crosses, and how many. The samples are
    `_samples`' (its arithmetic, step for step), the cells `grid_cells`', each once per path,
    summed in ascending cell order as `CostMap.crossed` and np.bincount sum them. `mark` is a
    zeroed int8 scratch grid, left zeroed."""
    m = len(counts)
    sums = np.zeros(m)
    ncells = np.zeros(m, np.int64)
    for k in range(m):
        lo, hi = first[k], first[k] + counts[k] - 1
        cells = np.empty(n[k] + counts[k], np.int64)
        found = 0
        j = lo
        off = offset[k]
        for i in range(n[k] + counts[k]):
            if i < n[k]:
                s = i * step
                # the last vertex at or before s (np.searchsorted's 'right' side, less one)
                while j + 1 <= hi and cum[j + 1] + off <= s + off:
                    j += 1
                jc = min(j, max(hi - 1, lo))
                nxt = min(jc + 1, hi)
                c0 = cum[jc]
                dc = cum[nxt] - c0
                f = (s - c0) / dc if dc > 0 else 0.0
                x = vx[jc] + f * (vx[nxt] - vx[jc])
                y = vy[jc] + f * (vy[nxt] - vy[jc])
            else:
                x, y = vx[lo + i - n[k]], vy[lo + i - n[k]]
            col = int(math.floor((x - ox) / res))
            row = int(math.floor((y - oy) / res))
            if row < 0 or row >= rows or col < 0 or col >= cols:
                continue
            cell = row * cols + col
            if mark[cell] == 0:
                mark[cell] = 1
                cells[found] = cell
                found += 1
        crossed = np.sort(cells[:found])
        total = 0.0
        for c in crossed:
            mark[c] = 0
            total += logdet[c] - lmin if relative else logdet[c]
        sums[k] = total
        ncells[k] = found
    return sums, ncells


class CostMap:
    """The virtual map's log det per cell, flattened once for fast lookups."""

    def __init__(self, vmap: VirtualMap) -> None:
        self.origin = np.asarray(vmap.origin_xy, dtype=float)
        self.res = float(vmap.resolution_m)
        self.shape = np.shape(vmap.cov_xx)
        self.logdet = np.asarray(vmap.logdet, dtype=float).reshape(-1)
        self.logdet_min = float(self.logdet.min()) if self.logdet.size else 0.0
        self._mark: np.ndarray | None = None  # terms_of's scratch: a zeroed flag per cell

    def padded(self, bounds_m: tuple[float, float, float, float]) -> CostMap:
        """This map grown, on its own lattice, to cover `bounds_m` (x0, y0, x1, y1): the new
        cells hold the map's worst value, an unobserved cell's (the prior). The search
        strategies (search.py) read it, so that a path outside the mapped area is not free."""
        origin, shape, (logdet,) = pad_grids([self.logdet.reshape(self.shape)], self.origin,
                                             self.res, bounds_m)
        out = object.__new__(CostMap)
        out.origin, out.res, out.shape = origin, self.res, shape
        out.logdet, out.logdet_min, out._mark = logdet.reshape(-1), self.logdet_min, None
        return out

    def crossed(self, paths: Sequence[np.ndarray], step_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(path index, flat cell) of every cell a path crosses, each once per path, and the
        length of each path."""
        x, y, pid, lengths = _samples_xy(paths, step_m)
        inside, cell = grid_cells(x, y, self.origin, self.res, self.shape)
        n = self.shape[0] * self.shape[1]
        key = np.sort(pid[inside] * n + cell)
        key = key[np.concatenate([[True], key[1:] != key[:-1]])] if len(key) else key
        return key // n, key % n, lengths  # (np.unique hashes integers: ten times slower)

    def crossed_cells(self, path: np.ndarray, step_m: float) -> np.ndarray:
        return self.crossed([path], step_m)[1]

    def terms_of(self, paths: Sequence[np.ndarray], step_m: float,
                 relative: bool = False) -> list[Terms]:
        """The terms of every path; `relative`: each cell's log det minus the map's L_min.
        The cells are `crossed`'s and the sums are theirs in its order, in compiled code."""
        if not len(paths):
            return []
        vx, vy, _, cum, _, first, counts, lengths, offset = _vertices(paths)
        n = np.ceil(lengths / step_m).astype(np.int64)
        if self._mark is None:
            self._mark = np.zeros(self.logdet.size, np.int8)
        sums, cells = _terms_kernel(vx, vy, cum, first, counts, n, offset, float(step_m),
                                    float(self.origin[0]), float(self.origin[1]),
                                    self.res, self.shape[0], self.shape[1], self.logdet,
                                    self.logdet_min if relative else 0.0, relative,
                                    self._mark)
        return [Terms(float(u), float(d), int(c))
                for u, d, c in zip(sums, lengths, cells, strict=True)]

    def terms(self, path: np.ndarray, step_m: float) -> Terms:
        return self.terms_of([path], step_m)[0]


def pad_grids(grids: Sequence[np.ndarray], origin: np.ndarray, res: float,
              bounds_m: tuple[float, float, float, float]
              ) -> tuple[np.ndarray, tuple[int, int], list[np.ndarray]]:
    """Grids of one lattice (rows, cols; row 0 at `origin`'s y) grown by whole cells until they
    cover `bounds_m`, each new cell at its grid's largest value: (origin, shape, grids)."""
    x0, y0, x1, y1 = bounds_m
    rows, cols = np.shape(grids[0])
    left = max(0, math.ceil((origin[0] - x0) / res))
    below = max(0, math.ceil((origin[1] - y0) / res))
    right = max(0, math.ceil((x1 - (origin[0] + cols * res)) / res))
    above = max(0, math.ceil((y1 - (origin[1] + rows * res)) / res))
    out = [np.pad(np.asarray(g, dtype=float), ((below, above), (left, right)),
                  constant_values=float(np.max(g)) if np.size(g) else 0.0) for g in grids]
    new_origin = np.array([origin[0] - left * res, origin[1] - below * res])
    return new_origin, (rows + below + above, cols + left + right), out


def compile_kernel() -> None:
    """Have `_terms_kernel` ready: numba compiles it at its first call (or loads it from its
    cache beside this file), which on a fresh install takes some seconds that the first replan
    would otherwise count as utility evaluation. The call is `terms_of`'s own, so its types are
    those of every later call."""
    if _terms_kernel.signatures:
        return
    s = np.ones((2, 2))
    CostMap(VirtualMap(0, (0.0, 0.0), 1.0, s, np.zeros_like(s), s)).terms_of(
        [np.array([[0.5, 0.5], [1.5, 1.5]])], 0.5)


def utility(terms: Terms, alpha_per_m: float) -> float:
    return -terms.uncertainty - alpha_per_m * terms.length_m
