"""The virtual map (paper Sec. III-B and IV-D, after Wang & Englot's EM exploration).

Every cell of a coarse grid (2 m) holds a 2x2 covariance of the position of whatever is in it.
It starts at the prior Sigma_0 = sigma_0^2 I. Each keyframe of the SLAM graph, with its marginal
Sigma_x (rotated from GTSAM's body frame into `map`), observes the cells its sonar would see: the
cells within range and aperture, along beams, up to and including the first occupied cell. A cell
at range r and bearing b from a keyframe at heading th is observed with

    Sigma = H1 Sigma_x H1^T  +  H2 Q H2^T,     Q = diag(sigma_b^2, sigma_r^2)
    H1 = [[1, 0, -r sin(th + b)], [0, 1, r cos(th + b)]]
    H2 = [[-r sin(th + b), cos(th + b)], [r cos(th + b), sin(th + b)]]

The first part is correlated with every other observation made from the same trajectory, the
second independent: the first observation of a cell replaces the prior, later ones are fused by
split covariance intersection (`sci.py`); a cell that ends up less certain than the prior keeps
the prior (`cap_at_prior`). Cell classes come from the 0.2 m occupancy grid by
max-pooling.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vmnav.services.mapper import sci
from vmnav.shared.geometry import covariance_to_map
from vmnav.shared.messages import OccupancyGrid, PoseGraph, VirtualMap

FREE, OCCUPIED, UNKNOWN = 0, 1, -1


@dataclass(frozen=True)
class VirtualMapParams:
    resolution_m: float
    prior_sigma_m: float
    range_m: float
    aperture_min_rad: float
    aperture_max_rad: float
    sigma_bearing_rad: float
    sigma_range_m: float
    occupied_percent: int
    free_percent: int
    beam_step_rad: float
    ray_step_m: float
    cap_at_prior: bool = True


def classify(occupancy: OccupancyGrid, resolution_m: float, occupied_percent: int,
             free_percent: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Coarse cell classes by max-pooling the fine grid: occupied if any fine cell is, free if
    any fine cell was seen free, unknown otherwise. Returns (classes, origin)."""
    k = max(1, int(round(resolution_m / occupancy.resolution_m)))
    grid = occupancy.occupancy
    rows = -(-grid.shape[0] // k)
    cols = -(-grid.shape[1] // k)
    padded = np.full((rows * k, cols * k), -1, dtype=np.int16)
    padded[: grid.shape[0], : grid.shape[1]] = grid
    blocks = padded.reshape(rows, k, cols, k).transpose(0, 2, 1, 3).reshape(rows, cols, k * k)
    seen = blocks >= 0
    occupied = (blocks >= occupied_percent).any(axis=-1)
    free = (seen & (blocks <= free_percent)).any(axis=-1)
    classes = np.full((rows, cols), UNKNOWN, dtype=np.int8)
    classes[free] = FREE
    classes[occupied] = OCCUPIED
    return classes, occupancy.origin_xy


def observed_cells(pose: tuple[float, float, float], classes: np.ndarray,
                   origin: tuple[float, float], p: VirtualMapParams) -> np.ndarray:
    """Flat indices of the cells a keyframe at `pose` sees, in beam order, each once."""
    rows, cols = classes.shape
    bearings = np.arange(p.aperture_min_rad, p.aperture_max_rad + 1e-9, p.beam_step_rad)
    ranges = np.arange(p.ray_step_m, p.range_m + 1e-9, p.ray_step_m)
    ang = pose[2] + bearings[:, None]
    x = pose[0] + ranges[None, :] * np.cos(ang)
    y = pose[1] + ranges[None, :] * np.sin(ang)
    col = np.floor((x - origin[0]) / p.resolution_m).astype(np.int64)
    row = np.floor((y - origin[1]) / p.resolution_m).astype(np.int64)
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    flat = np.where(inside, row * cols + col, -1)
    occupied = np.zeros_like(inside)
    occupied[inside] = classes.reshape(-1)[flat[inside]] == OCCUPIED
    # cells behind the first occupied cell of a beam are not seen; the occupied one is
    blocked = np.cumsum(occupied, axis=1) - occupied > 0
    seen = inside & ~blocked
    cells = flat[seen]
    # each cell once, where it first appears (np.unique sorts, several times slower here)
    order = np.arange(len(cells))
    first = np.full(rows * cols, len(cells))
    np.minimum.at(first, cells, order)
    return cells[first[cells] == order]


def _jacobians(pose: tuple[float, float, float], centers: np.ndarray, p: VirtualMapParams
               ) -> tuple[np.ndarray, np.ndarray]:
    """(H1 (N, 2, 3), the independent part H2 Q H2^T as (N, 3)) of cells with these centres."""
    dx = centers[:, 0] - pose[0]
    dy = centers[:, 1] - pose[1]
    r = np.hypot(dx, dy)
    a = np.arctan2(dy, dx)  # th + b: the beam's direction in `map`
    s, c = np.sin(a), np.cos(a)
    H1 = np.zeros((len(r), 2, 3))
    H1[:, 0, 0] = H1[:, 1, 1] = 1.0
    H1[:, 0, 2], H1[:, 1, 2] = -r * s, r * c
    H2 = np.stack([np.stack([-r * s, c], -1), np.stack([r * c, s], -1)], 1)
    Q = np.diag([p.sigma_bearing_rad**2, p.sigma_range_m**2])
    ind = H2 @ Q @ H2.transpose(0, 2, 1)
    return H1, np.stack([ind[:, 0, 0], ind[:, 0, 1], ind[:, 1, 1]], -1)


def _dependent(H1: np.ndarray, pose_cov_world: np.ndarray) -> np.ndarray:
    dep = H1 @ pose_cov_world @ H1.transpose(0, 2, 1)
    return np.stack([dep[:, 0, 0], dep[:, 0, 1], dep[:, 1, 1]], -1)


def observation(pose: tuple[float, float, float], pose_cov_world: np.ndarray,
                centers: np.ndarray, p: VirtualMapParams) -> tuple[np.ndarray, np.ndarray]:
    """(pose-correlated, independent) covariances, (N, 3) each, of cells with these centres."""
    H1, ind = _jacobians(pose, centers, p)
    return _dependent(H1, pose_cov_world), ind


@dataclass(frozen=True)
class Grid:
    """The coarse grid of one occupancy map: cell classes, origin and cell centres."""

    classes: np.ndarray
    origin: tuple[float, float]
    centers: np.ndarray  # (rows * cols, 2)

    @classmethod
    def of(cls, occupancy: OccupancyGrid, p: VirtualMapParams) -> Grid:
        classes, origin = classify(occupancy, p.resolution_m, p.occupied_percent, p.free_percent)
        rows, cols = classes.shape
        jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
        centers = np.column_stack([origin[0] + (jj.reshape(-1) + 0.5) * p.resolution_m,
                                   origin[1] + (ii.reshape(-1) + 0.5) * p.resolution_m])
        return cls(classes, (float(origin[0]), float(origin[1])), centers)

    @property
    def size(self) -> int:
        return self.classes.size


@dataclass(frozen=True)
class Footprint:
    """What a keyframe at one pose observes, whatever its covariance: the cells it sees (beam
    order), their H1 and the independent part of their observation covariance."""

    cells: np.ndarray
    h1: np.ndarray  # (N, 2, 3)
    independent: np.ndarray  # (N, 3)


def footprint(pose: tuple[float, float, float], grid: Grid, p: VirtualMapParams) -> Footprint:
    cells = observed_cells(pose, grid.classes, grid.origin, p)
    h1, ind = _jacobians(pose, grid.centers[cells], p)
    return Footprint(cells, h1, ind)


@dataclass
class Fusion:
    """The map's cells while keyframes are fused in: the pose-correlated and independent parts
    of each cell's covariance, and whether any keyframe has observed it yet."""

    dep: np.ndarray  # (n, 3)
    ind: np.ndarray  # (n, 3)
    observed: np.ndarray  # (n,) bool

    @classmethod
    def prior(cls, n: int, p: VirtualMapParams) -> Fusion:
        prior = np.array([p.prior_sigma_m**2, 0.0, p.prior_sigma_m**2])
        return cls(np.zeros((n, 3)), np.tile(prior, (n, 1)), np.zeros(n, dtype=bool))

    def copy(self) -> Fusion:
        return Fusion(self.dep.copy(), self.ind.copy(), self.observed.copy())

    def add(self, fp: Footprint, theta: float, body_cov: np.ndarray,
            only: np.ndarray | None = None) -> None:
        """Fuse one keyframe's observations (of the cells where `only` is True, if given)."""
        cells, h1, ind_new = fp.cells, fp.h1, fp.independent
        if only is not None:
            sel = only[cells]
            if not sel.any():
                return
            cells, h1, ind_new = cells[sel], h1[sel], ind_new[sel]
        if len(cells) == 0:
            return
        d_new = _dependent(h1, covariance_to_map(theta, np.reshape(body_cov, (3, 3))))
        # a first observation replaces the prior, later ones are fused by split CI (compiled)
        sci.fuse_into(self.dep, self.ind, self.observed, cells, d_new, ind_new, sci.WEIGHTS)

    def total(self, p: VirtualMapParams) -> np.ndarray:
        """Each cell's covariance (n, 3), capped at the prior when `cap_at_prior`."""
        total = self.dep + self.ind
        if p.cap_at_prior:
            # never less certain than knowing nothing: a cell seen only from badly localised
            # keyframes keeps the prior
            prior = np.array([p.prior_sigma_m**2, 0.0, p.prior_sigma_m**2])
            worse = total[:, 0] * total[:, 2] - total[:, 1] ** 2 > prior[0] * prior[2]
            total[worse] = prior
        return total


def message(total: np.ndarray, grid: Grid, p: VirtualMapParams, stamp_ns: int) -> VirtualMap:
    rows, cols = grid.classes.shape
    return VirtualMap(stamp_ns, grid.origin, p.resolution_m,
                      total[:, 0].reshape(rows, cols), total[:, 1].reshape(rows, cols),
                      total[:, 2].reshape(rows, cols), grid.classes.astype(np.int8))


def build(graph: PoseGraph, occupancy: OccupancyGrid, p: VirtualMapParams,
          stamp_ns: int) -> VirtualMap:
    grid = Grid.of(occupancy, p)
    fusion = Fusion.prior(grid.size, p)
    for pose, cov in zip(graph.poses, graph.covariances, strict=True):
        fusion.add(footprint(pose, grid, p), pose[2], np.asarray(cov))
    return message(fusion.total(p), grid, p, stamp_ns)


@dataclass(frozen=True)
class Snapshot:
    """A virtual map built by `IncrementalMap`, with what it was built from: per keyframe (in
    fusion order) its key, pose and the covariance its observations were fused with."""

    keys: tuple[int, ...]
    poses: tuple[tuple[float, float, float], ...]
    covariances: np.ndarray  # (K, 3, 3) body frame
    fusion: Fusion
    total: np.ndarray  # (n, 3)
    logdet: np.ndarray  # (n,)


class IncrementalMap:
    """The virtual map of a sequence of keyframe beliefs on one grid, rebuilt only where they
    changed: the cells observed by keyframes that are new, gone, moved, or whose covariance
    changed by more than `tolerance` (|log det| of the 3x3 marginal), are fused again from the
    prior over every keyframe that observes them, in order; every other cell keeps its value.
    With tolerance 0 the result equals a full `build` of the same beliefs. Footprints (which
    cells a keyframe at a pose sees) are kept per (key, pose)."""

    def __init__(self, grid: Grid, p: VirtualMapParams, tolerance: float = 0.0) -> None:
        self.grid, self.p, self.tolerance = grid, p, tolerance
        self._footprints: dict[tuple[int, tuple[float, float, float]], Footprint] = {}
        self._pending = np.zeros(grid.size, dtype=bool)  # cells a regrid changed the view of
        self._stacked: tuple[list[Any], tuple[np.ndarray, ...]] | None = None

    def footprint(self, key: int, pose: tuple[float, float, float]) -> Footprint:
        pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        fp = self._footprints.get((key, pose))
        if fp is None:
            fp = self._footprints[(key, pose)] = footprint(pose, self.grid, self.p)
        return fp

    def forget(self, keep: set[tuple[int, tuple[float, float, float]]]) -> None:
        """Drop the footprints of every (key, pose) not in `keep` (e.g. a previous replan's
        predicted keyframes, or where a keyframe was before the optimiser moved it)."""
        self._footprints = {k: v for k, v in self._footprints.items() if k in keep}
        self._stacked = None

    def regrid(self, grid: Grid) -> bool:
        """Move onto the grid of a newer occupancy map. Footprints change only where a cell
        became occupied or stopped being so; those are found again, and the next `update`
        fuses their old and new cells afresh. False (nothing kept) when the new grid has
        another shape or origin: `build` afresh."""
        if grid.classes.shape != self.grid.classes.shape or grid.origin != self.grid.origin:
            self._footprints.clear()
            self.grid, self._stacked = grid, None
            return False
        changed = ((grid.classes == OCCUPIED) != (self.grid.classes == OCCUPIED)).reshape(-1)
        self.grid, self._stacked = grid, None
        if not changed.any():
            return True
        # here, not at the top: a mission's mapper builds once and never regrids, and
        # scipy.spatial is a third of its process's imports
        from scipy.spatial import cKDTree

        tree = cKDTree(grid.centers[changed])
        reach = self.p.range_m + self.p.resolution_m * math.sqrt(2.0)
        for (key, pose), fp in list(self._footprints.items()):
            if not tree.query_ball_point(pose[:2], reach):
                continue
            new = footprint(pose, grid, self.p)
            if not np.array_equal(new.cells, fp.cells):
                self._pending[fp.cells] = True
                self._pending[new.cells] = True
            self._footprints[(key, pose)] = new
        return True

    def build(self, keys: Sequence[int], poses: Sequence[tuple[float, float, float]],
              covariances: np.ndarray) -> Snapshot:
        covariances = np.array(covariances, dtype=float).reshape(-1, 3, 3)
        fusion = Fusion.prior(self.grid.size, self.p)
        self._pending = np.zeros(self.grid.size, dtype=bool)
        self._fuse(fusion, keys, poses, covariances, np.ones(self.grid.size, dtype=bool))
        return self._snapshot(keys, poses, covariances, fusion)

    def _stack(self, keys: Sequence[int], poses: Sequence[tuple[float, float, float]],
               remember: bool = True) -> tuple[np.ndarray, ...]:
        """The footprints of these keyframes end to end: (lengths, cells, a, b, independent);
        the stack last remembered is reused when it is a prefix of this one (the graph's, for
        the graph and a candidate's predicted keyframes after it)."""
        pairs = [(int(k), (float(q[0]), float(q[1]), float(q[2])))
                 for k, q in zip(keys, poses, strict=True)]
        done, parts = 0, []
        if self._stacked is not None and pairs[:len(self._stacked[0])] == self._stacked[0]:
            done = len(self._stacked[0])
            parts.append(self._stacked[1])
        fps = [self.footprint(k, q) for k, q in pairs[done:]]
        if fps:
            cells = np.concatenate([fp.cells for fp in fps]).astype(np.int64)
            h1 = np.concatenate([fp.h1 for fp in fps])
            ind = np.concatenate([fp.independent for fp in fps])
            lengths = np.array([len(fp.cells) for fp in fps], dtype=np.int64)
            parts.append((lengths, cells, np.ascontiguousarray(h1[:, 0, 2]),
                          np.ascontiguousarray(h1[:, 1, 2]), ind))
        if len(parts) == 2:
            stacked = tuple(np.concatenate([a, b]) for a, b in zip(*parts, strict=True))
        elif parts:
            stacked = parts[0]
        else:
            stacked = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0),
                       np.zeros((0, 3)))
        if remember and done == 0:
            self._stacked = (pairs, stacked)
        return stacked

    def _fuse(self, fusion: Fusion, keys: Sequence[int],
              poses: Sequence[tuple[float, float, float]], covariances: np.ndarray,
              only: np.ndarray, remember: bool = True) -> None:
        lengths, cells, a, b, ind = self._stack(keys, poses, remember)
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        theta = np.array([q[2] for q in poses], dtype=float)
        world = covariance_to_map(theta, covariances)
        sci.fuse_keyframes(fusion.dep, fusion.ind, fusion.observed, starts, cells, a, b, ind,
                           np.ascontiguousarray(world), only, sci.WEIGHTS)

    def update(self, base: Snapshot, keys: Sequence[int],
               poses: Sequence[tuple[float, float, float]], covariances: np.ndarray) -> Snapshot:
        """The map of these beliefs, from `base` (built on the same grid). A cell that only new
        keyframes at the end of the sequence observe besides unchanged ones goes on from its
        base value with just their observations; a cell that a changed, moved or dropped
        keyframe observes is fused again from the prior."""
        covariances = np.array(covariances, dtype=float).reshape(-1, 3, 3)
        old = {k: i for i, k in enumerate(base.keys)}
        again, self._pending = self._pending, np.zeros(self.grid.size, dtype=bool)
        fresh = np.zeros(self.grid.size, dtype=bool)
        base_ld = _logdet3(base.covariances)
        new_ld = _logdet3(covariances)
        # the new keyframes after the last one the base holds: its map can go on with them
        known = [i for i, k in enumerate(keys) if k in old]
        tail = (known[-1] + 1) if known else 0
        for i, (key, pose) in enumerate(zip(keys, poses, strict=True)):
            j = old.get(key)
            if j is None:
                (fresh if i >= tail else again)[self.footprint(key, pose).cells] = True
                continue
            if tuple(base.poses[j]) == tuple(pose) and (
                    abs(new_ld[i] - base_ld[j]) <= self.tolerance):
                covariances[i] = base.covariances[j]  # unchanged: keep what the base used
                continue
            again[self.footprint(key, pose).cells] = True
            again[self.footprint(key, base.poses[j]).cells] = True
        kept = set(keys)
        for key, pose in zip(base.keys, base.poses, strict=True):
            if key not in kept:
                again[self.footprint(key, pose).cells] = True
        fusion = base.fusion.copy()
        fusion.dep[again] = 0.0
        fusion.ind[again] = Fusion.prior(1, self.p).ind[0]
        fusion.observed[again] = False
        if again.any():
            self._fuse(fusion, keys, poses, covariances, again)
        onward = fresh & ~again
        if onward.any():
            self._fuse(fusion, keys[tail:], poses[tail:], covariances[tail:], onward,
                       remember=False)
        return self._snapshot(keys, poses, covariances, fusion, base, again | fresh)

    def _snapshot(self, keys: Sequence[int], poses: Sequence[tuple[float, float, float]],
                  covariances: np.ndarray, fusion: Fusion, base: Snapshot | None = None,
                  affected: np.ndarray | None = None) -> Snapshot:
        if base is None or affected is None:
            total = fusion.total(self.p)
            logdet = np.log(total[:, 0] * total[:, 2] - total[:, 1] ** 2)
        else:
            total, logdet = base.total.copy(), base.logdet.copy()
            part = Fusion(fusion.dep[affected], fusion.ind[affected], fusion.observed[affected])
            total[affected] = part.total(self.p)
            t = total[affected]
            logdet[affected] = np.log(t[:, 0] * t[:, 2] - t[:, 1] ** 2)
        return Snapshot(tuple(keys), tuple(tuple(map(float, q)) for q in poses),
                        np.asarray(covariances, dtype=float).reshape(-1, 3, 3), fusion, total,
                        logdet)

    def message(self, snap: Snapshot, stamp_ns: int) -> VirtualMap:
        return message(snap.total, self.grid, self.p, stamp_ns)


def _logdet3(covariances: np.ndarray) -> np.ndarray:
    c = np.asarray(covariances, dtype=float).reshape(-1, 3, 3)
    if len(c) == 0:
        return np.zeros(0)
    return np.linalg.slogdet(c)[1]
