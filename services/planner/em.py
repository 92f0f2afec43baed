"""The EM baseline (the paper's Sec. V comparison, after Wang & Englot's EM exploration and the
Bruce exploration planner): full belief propagation along every candidate path.

For a candidate path:
  1. keyframes along it, by the SLAM's own rule (every `keyframe_distance_m` of travel or
     `keyframe_angle_deg` of turn from the previous keyframe, starting at the graph's last one);
  2. the factors the SLAM would add: odometry between consecutive keyframes with its odometry
     noise; a sequential ICP factor with ICP noise where at least min_points / p_detect map
     points lie within the sonar's range and aperture; and a loop closure to the old keyframe
     (prior or mission, within the SLAM's loop search radius, heading gate and minimum
     separation) that sees the most of those points, when it sees at least as many. Its
     measurement is the predicted relative pose itself, its noise the SLAM's loop noise floor
     scaled by 1 / p_detect (sigmas by sqrt(1 / p_detect)). An absolute heading factor per
     keyframe, when the SLAM has one (`slam.heading_sigma_rad`);
  3. the marginal of every keyframe, past and predicted, equal to gtsam.Marginals of the
     current graph (rebuilt from `slam/graph` by the SLAM's own `rebuild`) with the predicted
     factors added, linearised at the current estimate and the predicted poses (zero residuals:
     nothing moves), by a low-rank update (propagation.py);
  4. the virtual map from all those beliefs with the mapper's builder, incrementally: only the
     cells observed by keyframes whose marginal changed noticeably, and by the new ones;
  5. U_EM = - sum over the map's cells of log det Sigma_v' - alpha * length: every cell, as in
     Wang & Englot's virtual map (`em.cells` = "non-free": only the cells not known to be free
     water, as Bruce's code sums).

The map points are the occupancy map's obstacle cells, down-sampled to `point_voxel_m` (Bruce
counts its SLAM map points, down-sampled alike). Loops are forecast by counting points, never by
running ICP.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from vmnav.services.mapper.builder import (
    FREE,
    Grid,
    IncrementalMap,
    Snapshot,
    VirtualMapParams,
)
from vmnav.services.planner.propagation import Propagator
from vmnav.services.planner.strategies import Beliefs, Scored
from vmnav.services.planner.utility import Terms, samples_of
from vmnav.shared import topics
from vmnav.shared.geometry import polyline_length
from vmnav.shared.messages import Factor, OccupancyGrid, PoseGraph


@dataclass(frozen=True)
class EmParams:
    """Everything EM needs, passed explicitly (the factory reads it from the config)."""

    alpha_per_m: float
    step_m: float  # the path is walked this finely to place keyframes
    keyframe_distance_m: float
    keyframe_angle_rad: float
    odometry_cov: np.ndarray  # 3x3
    icp_cov: np.ndarray  # 3x3, the ICP noise
    loop_cov: np.ndarray  # 3x3, the loop noise before the 1 / p_detect inflation
    heading_sigma_rad: float  # 0: no absolute heading factor
    loop_search_radius_m: float
    loop_min_separation: int
    loop_max_heading_rad: float
    range_m: float
    aperture_min_rad: float
    aperture_max_rad: float
    p_detect: float
    min_points: int
    point_voxel_m: float
    occupied_percent: int  # an occupancy cell this likely occupied is a map point
    marginal_tolerance: float  # |change of log det| of a marginal that counts as a change
    vmap: VirtualMapParams
    cells: str = "all"  # the cells U_EM sums over: "all" or "non-free" (Bruce's code)

    @property
    def min_visible(self) -> float:
        return self.min_points / self.p_detect


# -- 1. keyframes along a path


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def predict_keyframes(path: np.ndarray, last: tuple[float, float, float], distance_m: float,
                      angle_rad: float, step_m: float) -> np.ndarray:
    """Keyframe poses (P, 3) along `path` (heading: the direction of travel) by the SLAM's rule,
    the first measured from the last keyframe `last`; the path's end is always one."""
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(path) < 2:
        return np.zeros((0, 3))
    pts, _, _ = samples_of([path], step_m)
    pts = pts[: len(pts) - len(path)]  # the samples along the path (its vertices follow them)
    pts = np.vstack([pts, path[-1]])
    seg = np.diff(pts, axis=0)
    moving = np.hypot(*seg.T) > 1e-9
    pts, seg = pts[1:][moving], seg[moving]
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    out: list[tuple[float, float, float]] = []
    ref = last
    for (x, y), th in zip(pts, heading, strict=True):
        if (math.hypot(x - ref[0], y - ref[1]) >= distance_m
                or abs(float(_wrap(th - ref[2]))) >= angle_rad):
            ref = (float(x), float(y), float(th))
            out.append(ref)
    if len(pts) and (not out or out[-1][:2] != (float(pts[-1, 0]), float(pts[-1, 1]))):
        out.append((float(pts[-1, 0]), float(pts[-1, 1]), float(heading[-1])))
    return np.array(out, dtype=float).reshape(-1, 3)


# -- 2. the factors the SLAM would add


@dataclass(frozen=True)
class MapPoints:
    xy: np.ndarray  # (N, 2)
    tree: cKDTree

    @classmethod
    def of(cls, occupancy: OccupancyGrid, occupied_percent: int, voxel_m: float) -> MapPoints:
        grid = np.asarray(occupancy.occupancy)
        i, j = np.nonzero(grid >= occupied_percent)
        res = float(occupancy.resolution_m)
        xy = np.asarray(occupancy.origin_xy) + (np.column_stack([j, i]) + 0.5) * res
        if len(xy):
            cells = np.unique(np.floor(xy / voxel_m).astype(np.int64), axis=0)
            xy = (cells + 0.5) * voxel_m
        xy = xy.reshape(-1, 2)
        return cls(xy, cKDTree(xy))


def in_view(points: np.ndarray, pose: Sequence[float], p: EmParams) -> np.ndarray:
    """Mask of the points within the sonar's range and aperture from `pose`."""
    d = points - np.asarray(pose[:2])
    r = np.hypot(d[:, 0], d[:, 1])
    bearing = _wrap(np.arctan2(d[:, 1], d[:, 0]) - pose[2])
    return (r <= p.range_m) & (bearing >= p.aperture_min_rad) & (bearing <= p.aperture_max_rad)


def visible(points: MapPoints, pose: Sequence[float], p: EmParams) -> np.ndarray:
    """Indices of the map points a keyframe at `pose` sees (range and aperture)."""
    near = np.asarray(points.tree.query_ball_point(np.asarray(pose[:2]), p.range_m),
                      dtype=np.int64)
    if len(near) == 0:
        return near
    return np.sort(near[in_view(points.xy[near], pose, p)])


def _cov9(c: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(c).reshape(9))


def _between(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    r = gtsam.Pose2(*a).between(gtsam.Pose2(*b))
    return (r.x(), r.y(), r.theta())


@dataclass(frozen=True)
class Prediction:
    keys: tuple[int, ...]  # of the predicted keyframes, after the graph's last
    poses: np.ndarray  # (P, 3)
    factors: tuple[Factor, ...]
    visible: tuple[int, ...]  # map points each predicted keyframe sees

    @property
    def loops(self) -> list[tuple[int, int]]:
        return [f.keys for f in self.factors if f.kind == "loop"]  # type: ignore[misc]

    @property
    def icp(self) -> list[tuple[int, int]]:
        return [f.keys for f in self.factors if f.kind == "icp"]  # type: ignore[misc]


def predict_factors(graph: PoseGraph, poses: np.ndarray, points: MapPoints,
                    p: EmParams) -> Prediction:
    """The factors the SLAM would add for keyframes at `poses` after the graph's last one."""
    keys_old = np.asarray(graph.keys, dtype=np.int64)
    old = np.asarray(graph.poses, dtype=float).reshape(-1, 3)
    last_key, prev = int(keys_old[-1]), tuple(old[-1])
    old_tree = cKDTree(old[:, :2]) if len(old) else None
    odo9, icp9 = _cov9(p.odometry_cov), _cov9(p.icp_cov)
    loop9 = _cov9(p.loop_cov / p.p_detect)
    factors: list[Factor] = []
    counts: list[int] = []
    keys: list[int] = []
    for n, pose in enumerate(poses):
        key = last_key + 1 + n
        keys.append(key)
        pose = tuple(float(v) for v in pose)
        z = _between(prev, pose)
        factors.append(Factor(kind="odometry", keys=(key - 1, key), measurement=z,
                              covariance=odo9))
        if p.heading_sigma_rad > 0:
            big = 1e6
            factors.append(Factor(kind="prior", keys=(key,), measurement=pose, covariance=_cov9(
                np.diag([big, big, p.heading_sigma_rad**2]))))
        seen = visible(points, pose, p)
        counts.append(len(seen))
        if len(seen) >= p.min_visible:
            factors.append(Factor(kind="icp", keys=(key - 1, key), measurement=z,
                                  covariance=icp9))
            j = _loop_target(seen, pose, key, keys_old, old, old_tree, points, p)
            if j is not None:
                factors.append(Factor(kind="loop", keys=(int(keys_old[j]), key),
                                      measurement=_between(old[j], pose), covariance=loop9))
        prev = pose
    return Prediction(tuple(keys), np.asarray(poses, dtype=float).reshape(-1, 3),
                      tuple(factors), tuple(counts))


def _loop_target(seen: np.ndarray, pose: tuple[float, float, float], key: int,
                 keys_old: np.ndarray, old: np.ndarray, old_tree: cKDTree | None,
                 points: MapPoints, p: EmParams) -> int | None:
    """Index (into the graph) of the old keyframe that sees the most of the points `seen` (of
    equals, the nearest), when it sees at least min_points / p_detect of them. Candidates as
    the SLAM takes them: within its search radius, similar heading, its minimum separation
    back."""
    if old_tree is None:
        return None
    near = np.sort(np.asarray(old_tree.query_ball_point(pose[:2], p.loop_search_radius_m),
                              dtype=np.int64))
    near = near[(keys_old[near] <= key - p.loop_min_separation)
                & (np.abs(_wrap(old[near, 2] - pose[2])) <= p.loop_max_heading_rad)]
    best, best_rank = None, (0, 0.0)
    xy = points.xy[seen]
    for j in near:
        # the most points; of equals, the nearest (then the oldest)
        rank = (int(in_view(xy, old[j], p).sum()), -math.dist(old[j, :2], pose[:2]))
        if rank > best_rank:
            best, best_rank = int(j), rank
    return best if best is not None and best_rank[0] >= p.min_visible else None


# -- 4 and 5. the virtual map and the utility


@dataclass(frozen=True)
class Evaluation:
    prediction: Prediction
    covariances: np.ndarray  # (K + P, 3, 3) body frame
    snapshot: Snapshot
    terms: Terms
    utility: float

    @property
    def final_covariance(self) -> np.ndarray:
        return self.covariances[-1]


class EmStrategy:
    """`em`: scores each candidate by propagating the SLAM's belief along it. Keeps, between
    calls, what depends only on its inputs: the GTSAM graph of the latest `slam/graph`, the map
    points and grid of the latest occupancy map, and the current beliefs' virtual map (updated
    incrementally from the previous one), so every result is a function of the inputs."""

    name = "em"
    requires = (topics.SLAM_GRAPH,)
    uses_revisits = True

    def __init__(self, params: EmParams) -> None:
        self.p = params
        self._graph: Propagator | None = None
        self._occupancy: OccupancyGrid | None = None
        self._points: MapPoints | None = None
        self._map: IncrementalMap | None = None
        self._base: Snapshot | None = None

    def compile_kernels(self) -> None:
        """Have the virtual-map builder's compiled kernels ready (numba compiles them at their
        first call, or loads them from its cache): the planner calls this before its first
        replan, so that a fresh install's first evaluation does not count compiling. A map of
        a few cells is built and updated by the code the evaluations use, so the kernels get
        the types of every later call; nothing of it is kept."""
        occupancy = OccupancyGrid(0, (0.0, 0.0), 1.0, np.zeros((8, 8), np.int8))
        grid = Grid.of(occupancy, self.p.vmap)
        scratch = IncrementalMap(grid, self.p.vmap, self.p.marginal_tolerance)
        covs = np.tile(np.eye(3) * 0.01, (2, 1, 1))
        base = scratch.build([0], [(1.0, 4.0, 0.0)], covs[:1])
        scratch.update(base, [0, 1], [(1.5, 4.0, 0.0), (2.0, 4.0, 0.0)], covs)

    # -- inputs, kept while they stay the same

    def _prepare(self, beliefs: Beliefs) -> tuple[Propagator, Snapshot]:
        assert beliefs.graph is not None and beliefs.occupancy is not None
        p = self.p
        if self._graph is None or self._graph.message is not beliefs.graph:
            self._graph = Propagator(beliefs.graph)
        if self._occupancy is not beliefs.occupancy:
            self._occupancy = beliefs.occupancy
            self._points = MapPoints.of(beliefs.occupancy, p.occupied_percent, p.point_voxel_m)
            grid = Grid.of(beliefs.occupancy, p.vmap)
            if self._map is None or not self._map.regrid(grid):
                self._map, self._base = IncrementalMap(grid, p.vmap, p.marginal_tolerance), None
        assert self._map is not None
        g, covs = self._graph.message, self._graph.sigma
        keep = set(zip(g.keys, map(tuple, g.poses), strict=True))
        if self._base is not None:
            keep |= set(zip(self._base.keys, self._base.poses, strict=True))
        self._map.forget(keep)
        if self._base is None:
            self._base = self._map.build(g.keys, g.poses, covs)
        else:
            self._base = self._map.update(self._base, g.keys, g.poses, covs)
        return self._graph, self._base

    def evaluate(self, path: np.ndarray, beliefs: Beliefs) -> Evaluation:
        base_graph, base = self._prepare(beliefs)
        return self._evaluate(path, base_graph, base)

    def _evaluate(self, path: np.ndarray, base_graph: Propagator, base: Snapshot) -> Evaluation:
        p = self.p
        g = base_graph.message
        assert self._points is not None and self._map is not None
        poses = predict_keyframes(path, tuple(g.poses[-1]), p.keyframe_distance_m,
                                  p.keyframe_angle_rad, p.step_m)
        prediction = predict_factors(g, poses, self._points, p)
        covs = base_graph.marginals(prediction)
        keys = tuple(g.keys) + prediction.keys
        all_poses = tuple(g.poses) + tuple(tuple(q) for q in prediction.poses)
        snap = self._map.update(base, keys, all_poses, covs)
        counted = self._counted()
        changed = int(np.count_nonzero((snap.logdet != base.logdet) & counted))
        terms = Terms(float(snap.logdet[counted].sum()), polyline_length(path), changed)
        return Evaluation(prediction, covs, snap, terms,
                          -terms.uncertainty - p.alpha_per_m * terms.length_m)

    def _counted(self) -> np.ndarray:
        """The cells U_EM sums over: all, or (Bruce's code) those not known to be free."""
        assert self._map is not None
        classes = self._map.grid.classes.reshape(-1)
        if self.p.cells == "all":
            return np.ones(classes.shape, dtype=bool)
        return classes != FREE

    def score(self, paths: Sequence[np.ndarray], beliefs: Beliefs) -> list[Scored]:
        base_graph, base = self._prepare(beliefs)
        out = []
        for path in paths:
            e = self._evaluate(path, base_graph, base)
            out.append(Scored(e.terms, e.utility))
        return out
