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
from dataclasses import dataclass

import numpy as np

from vmnav.services.mapper import sci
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


def _world_cov(theta: float, body: np.ndarray) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R @ body @ R.T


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
    _, first = np.unique(cells, return_index=True)
    return cells[np.sort(first)]


def observation(pose: tuple[float, float, float], pose_cov_world: np.ndarray,
                centers: np.ndarray, p: VirtualMapParams) -> tuple[np.ndarray, np.ndarray]:
    """(pose-correlated, independent) covariances, (N, 3) each, of cells with these centres."""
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
    dep = H1 @ pose_cov_world @ H1.transpose(0, 2, 1)
    ind = H2 @ Q @ H2.transpose(0, 2, 1)
    return (np.stack([dep[:, 0, 0], dep[:, 0, 1], dep[:, 1, 1]], -1),
            np.stack([ind[:, 0, 0], ind[:, 0, 1], ind[:, 1, 1]], -1))


def build(graph: PoseGraph, occupancy: OccupancyGrid, p: VirtualMapParams,
          stamp_ns: int) -> VirtualMap:
    classes, origin = classify(occupancy, p.resolution_m, p.occupied_percent, p.free_percent)
    rows, cols = classes.shape
    n = rows * cols
    prior = np.array([p.prior_sigma_m**2, 0.0, p.prior_sigma_m**2])
    dep = np.zeros((n, 3))
    ind = np.tile(prior, (n, 1))  # the prior, until a first observation replaces it
    observed = np.zeros(n, dtype=bool)
    jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
    centers = np.column_stack([origin[0] + (jj.reshape(-1) + 0.5) * p.resolution_m,
                               origin[1] + (ii.reshape(-1) + 0.5) * p.resolution_m])
    for pose, cov in zip(graph.poses, graph.covariances, strict=True):
        cells = observed_cells(pose, classes, origin, p)
        if len(cells) == 0:
            continue
        d_new, i_new = observation(pose, _world_cov(pose[2], np.reshape(cov, (3, 3))),
                                   centers[cells], p)
        first = ~observed[cells]
        dep[cells[first]], ind[cells[first]] = d_new[first], i_new[first]
        again = cells[~first]
        if len(again):
            dep[again], ind[again] = sci.split_ci(dep[again], ind[again], d_new[~first],
                                                  i_new[~first])
        observed[cells] = True
    total = dep + ind
    if p.cap_at_prior:
        # never less certain than knowing nothing: a cell seen only from badly localised
        # keyframes keeps the prior
        worse = total[:, 0] * total[:, 2] - total[:, 1] ** 2 > prior[0] * prior[2]
        total[worse] = prior
    return VirtualMap(stamp_ns, (float(origin[0]), float(origin[1])), p.resolution_m,
                      total[:, 0].reshape(rows, cols), total[:, 1].reshape(rows, cols),
                      total[:, 2].reshape(rows, cols), classes.astype(np.int8))
