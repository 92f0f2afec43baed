"""The sonar SLAM service. It consumes only sensor topics, never `sim/truth`.

inputs:  sensors/dvl, sensors/imu, sensors/sonar
outputs: slam/pose (every tick), and per keyframe the pose graph (whole on slam/graph every
         `graph_whole_every` keyframes, what changed since on slam/graph_patch in between:
         shared/graph_feed.py), slam/scan, the occupancy map
         (the whole grid on slam/occupancy every `occupancy_whole_every` keyframes, the cells
         changed since on slam/occupancy_patch in between: shared/occupancy_feed.py),
         slam/timing (wall time of the keyframe update, of the map update, of each stage
         of loop verification run in a tick between keyframes, of each tick's share of the
         submaps a loop closure moved, "map_moves", and of its share of the marginals
         recomputed after a loop closure)

Per keyframe (every `keyframe_distance_m` or `keyframe_angle_deg` of dead-reckoned motion):
  1. the sonar features since the last keyframe, carried into the new keyframe's frame by dead
     reckoning, are its scan;
  2. an odometry factor from dead reckoning, and an ICP factor when the scan matches the previous
     keyframes' scans well enough (else the odometry factor stands alone);
  3. the loop closures the `LoopCloser` (services/slam/loops.py) accepts, verified since the
     previous keyframe; iSAM2 update;
  4. the new keyframe's loop candidates go to the `LoopCloser`, which verifies them one stage
     per tick until the next keyframe, so that no tick carries a whole loop search;
  5. the occupancy submap of the keyframe; submaps of keyframes the optimiser moved move along
     (when a loop closure moves more of them than `occupancy_placements_per_tick` placements,
     that many per tick between keyframes, the grid going out as soon as they are all done:
     until then the map published is the one from before the closure).

Marginals: after a keyframe without loop closures only the `marginals_recent` keyframes before
it are recomputed (information from a new odometry factor fades within a few keyframes). A loop
closure changes every keyframe's marginal, but recomputing them all at its keyframe was that
keyframe's largest cost past a few hundred keyframes: the recent ones are recomputed at once,
the older ones `marginals_per_tick` per tick between keyframes after it, newest first (a loop
joined while a pass is under way queues another pass). Until its turn an old keyframe keeps its
marginal from before the loop, the larger one, in the published graph. Loop closure does not
wait: it reads marginals computed since the loop (`marginal`: a stale one is recomputed when
read), and gates the old keyframes first by the larger stale ones (`marginal_bound`), so that
only those the gate may admit are recomputed. The schedule is a fixed rule of ticks and
keyframes, so the result does not depend on wall time.

From a prior (`load_prior`, a mission): the prior's keyframes, scans and factors come first (the
paper's initial factor graph f^0), its occupancy map lies under the mission's submaps, the first
mission keyframe is tied to the known launch pose with the prior noise, and loop closures search
the prior's keyframes as well as the mission's own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from vmnav.services.slam import ahrs, features, registration
from vmnav.services.slam.backend import Backend, world_covariance
from vmnav.services.slam.ekf import DeadReckoning
from vmnav.services.slam.loops import LoopCloser
from vmnav.services.slam.occupancy import DeformableOccupancy
from vmnav.shared import graph_feed, occupancy_feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import SlamConfig
from vmnav.shared.messages import Factor, KeyframeScan, PoseEstimate, PoseGraph, Timing


def _pose(p: gtsam.Pose2) -> tuple[float, float, float]:
    return (p.x(), p.y(), p.theta())


def _cov9(c: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(c).reshape(9))


@dataclass
class Keyframe:
    key: int
    stamp_ns: int
    dr: gtsam.Pose2  # dead-reckoned pose at the keyframe
    points: np.ndarray  # cleaned features, keyframe frame
    free: np.ndarray
    hits: np.ndarray


@dataclass
class Pending:
    """What the sonar saw since the last keyframe, each image with its dead-reckoned pose."""

    scans: list[tuple[gtsam.Pose2, np.ndarray, np.ndarray, np.ndarray]] = field(
        default_factory=list)


class Slam:
    inputs = (topics.DVL, topics.IMU, topics.SONAR)

    def __init__(self, name: str, cfg: SlamConfig, dr: DeadReckoning,
                 occupancy: DeformableOccupancy, loops: LoopCloser,
                 ahrs_params: ahrs.AhrsParams | None = None) -> None:
        self.name, self.cfg, self.dr, self.occupancy = name, cfg, dr, occupancy
        self.loops = loops
        # the AHRS heading as factors, its bias a variable (slam.ahrs_bias_factors)
        self.ahrs_params = ahrs_params
        self.ahrs = ahrs.AhrsAverage() if ahrs_params is not None else None
        self.outputs = (topics.SLAM_POSE, *graph_feed.TOPICS, topics.SLAM_SCAN,
                        *occupancy_feed.TOPICS, topics.timing(name))
        self.backend = Backend()
        self.graph_sender = graph_feed.Sender(cfg.graph_whole_every)
        self.keyframes: list[Keyframe] = []
        self.pending = Pending()
        self.icp_accepted = 0
        self.marginals: dict[int, np.ndarray] = {}
        self._cov_tuples: dict[int, tuple[np.ndarray, tuple[float, ...]]] = {}
        self._odo_cov = np.diag(np.square(cfg.odometry_sigmas))
        self.first_key = 0  # keyframes before it come from the prior
        # the pass over old marginals after a loop closure: the next key it recomputes (-1:
        # none under way), and whether a loop joined since it began (another pass then); a
        # marginal is stale while it was computed before the latest loop closure
        self._sweep_next = -1
        self._sweep_again = False
        self._loops_joined = 0
        self._computed: dict[int, int] = {}  # key: self._loops_joined when computed

    def load_prior(self, graph: PoseGraph, scans: dict[int, KeyframeScan]) -> None:
        """Start from a prior exploration's graph and keyframe scans."""
        if self.keyframes:
            raise RuntimeError("a prior goes in before the first keyframe")
        for key, stamp, pose in zip(graph.keys, graph.stamps_ns, graph.poses, strict=True):
            scan = scans.get(key)
            points = (np.asarray(scan.points_xy, dtype=float) if scan is not None
                      else np.zeros((0, 2)))
            empty = np.zeros((0, 2))
            self.keyframes.append(Keyframe(key, stamp, gtsam.Pose2(*pose), points, empty, empty))
            self.backend.add_keyframe(key, gtsam.Pose2(*pose))
        for key in ahrs.bias_keys(graph.factors):
            self.backend.add_bias(key, 0.0)  # linear in its factors: one update solves it
        for f in graph.factors:
            self.backend.add(f)
        self.backend.update()
        self.first_key = len(self.keyframes)
        self.marginals = {k.key: self.backend.marginal(k.key) for k in self.keyframes}

    # -- inputs

    def _on_sonar(self, env: Envelope, out: list[Envelope]) -> None:
        msg = env.decode()
        rows, cols, intensities = features.detections(msg, self.cfg.cfar)
        if self.cfg.feature_returns == "first":
            points = features.polar_to_xy(msg, *features.first_returns(rows, cols, intensities))
        else:
            points = features.polar_to_xy(msg, rows, cols)
        free, hits = features.free_space(msg, rows, cols, self.cfg.occupancy_free_step_m)
        dr = gtsam.Pose2(*self.dr.pose)
        self.pending.scans.append((dr, points, free, hits))
        if self._keyframe_due(dr):
            wall0 = time.perf_counter()
            kf = self._keyframe(env.stamp_ns, dr)
            wall1 = time.perf_counter()
            self._publish(kf, out)
            wall2 = time.perf_counter()
            # the keyframe update (registration, loop search, iSAM2, marginals) and the map
            # update with the messages, timed apart
            out.append(Envelope.wrap(topics.timing(self.name), env.stamp_ns,
                                     Timing(name="keyframe", wall_s=wall1 - wall0)))
            out.append(Envelope.wrap(topics.timing(self.name), env.stamp_ns,
                                     Timing(name="map", wall_s=wall2 - wall1)))

    def _keyframe_due(self, dr: gtsam.Pose2) -> bool:
        if len(self.keyframes) == self.first_key:
            return True
        delta = self.keyframes[-1].dr.between(dr)
        return (math.hypot(delta.x(), delta.y()) >= self.cfg.keyframe_distance_m
                or abs(delta.theta()) >= math.radians(self.cfg.keyframe_angle_deg))

    # -- keyframes

    def _gather(self, dr: gtsam.Pose2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pts, free, hits = [], [], []
        for pose, p, f, h in self.pending.scans:
            rel = _pose(dr.between(pose))
            pts.append(registration.transform(p, rel))
            free.append(registration.transform(f, rel))
            hits.append(registration.transform(h, rel))
        self.pending = Pending()
        cfg = self.cfg
        cleaned = features.clean(np.vstack(pts), cfg.voxel_m, cfg.outlier_radius_m,
                                 cfg.outlier_min_neighbors)
        return cleaned, np.vstack(free), np.vstack(hits)

    def submap(self, keys: range, frame: gtsam.Pose2) -> np.ndarray:
        """Points of keyframes `keys`, in the frame of pose `frame` (current estimates)."""
        parts = [registration.transform(self.keyframes[k].points,
                                        _pose(frame.between(self.backend.pose(k))))
                 for k in keys if len(self.keyframes[k].points)]
        return np.vstack(parts) if parts else np.zeros((0, 2))

    def _keyframe(self, stamp_ns: int, dr: gtsam.Pose2) -> Keyframe:
        cfg = self.cfg
        key = len(self.keyframes)
        points, free, hits = self._gather(dr)
        kf = Keyframe(key, stamp_ns, dr, points, free, hits)
        loops = self.loops.finish(key - 1, self) if key > self.first_key else []
        self.keyframes.append(kf)
        if key == self.first_key:
            self.backend.add_keyframe(key, dr)
            self._ahrs_factors(kf, None)
            self.backend.add(Factor(kind="prior", keys=(key,), measurement=_pose(dr),
                                    covariance=_cov9(np.diag(np.square(cfg.prior_sigmas)))))
        else:
            prev = self.keyframes[key - 1]
            odometry = prev.dr.between(dr)
            self.backend.add_keyframe(key, self.backend.pose(key - 1).compose(odometry))
            self._ahrs_factors(kf, prev)
            self.backend.add(Factor(kind="odometry", keys=(key - 1, key),
                                    measurement=_pose(odometry), covariance=_cov9(self._odo_cov)))
            self._sequential_match(key, odometry)
        for factor in self._absolute_factors(kf):
            self.backend.add(factor)
        for loop in loops:
            self.backend.add(Factor(kind="loop", keys=(loop.j, loop.i),
                                    measurement=_pose(loop.z),
                                    covariance=_cov9(loop.covariance),
                                    robust=cfg.robust_kernel))
        if loops:
            self.backend.update(extra_iterations=2)
            recent = key - cfg.marginals_recent
            self._loops_joined += 1
            if cfg.marginals_per_tick == 0 or recent <= 0:
                self._refresh_marginals(0)
            else:
                # the recent ones now, the older ones over the ticks to come (module docstring)
                self._refresh_marginals(recent)
                if self._sweep_next < 0:
                    self._sweep_next = recent - 1
                else:
                    self._sweep_again = True
        else:
            self.backend.update()
            # a keyframe joined by odometry (and ICP) changes the marginals of its recent
            # predecessors only: information reaches back along the chain through the
            # odometry's noise and fades within a few keyframes
            self._refresh_marginals(key - cfg.marginals_recent)
        self.loops.propose(key, self)
        return kf

    def _ahrs_factors(self, kf: Keyframe, prev: Keyframe | None) -> None:
        """Keyframe `kf`'s AHRS heading and bias link, with slam.ahrs_bias_factors
        (services/slam/ahrs.py); its bias starts where the previous one's estimate is."""
        if self.ahrs is None or self.ahrs_params is None:
            return
        heading = self.ahrs.take(kf.stamp_ns)
        self.backend.add_bias(kf.key, 0.0 if prev is None else self.backend.bias(prev.key))
        for f in ahrs.factors(self.ahrs_params, kf.key, kf.stamp_ns,
                              None if prev is None else (prev.key, prev.stamp_ns), heading):
            self.backend.add(f)

    def _absolute_factors(self, kf: Keyframe) -> list[Factor]:
        """Unary factors on keyframe `kf` beyond the start's prior: none in the paper's model."""
        if self.cfg.heading_sigma_rad <= 0:
            return []
        # optional (off in the paper's model): the IMU's heading is absolute; without it the
        # graph's heading variance random-walks with the odometry's between loops
        big = 1e6
        return [Factor(kind="prior", keys=(kf.key,), measurement=_pose(kf.dr),
                       covariance=_cov9(np.diag([big, big, self.cfg.heading_sigma_rad**2])))]

    # -- what loop closure reads (services/slam/loops.py GraphView)

    def pose(self, key: int) -> gtsam.Pose2:
        return self.backend.pose(key)

    def marginal(self, key: int) -> np.ndarray:
        # loop closure reads the current marginal: a stale one is recomputed now
        if key in self.marginals and self._computed.get(key, 0) < self._loops_joined:
            self._compute_marginal(key)
        return self.marginals.get(key, np.zeros((3, 3)))

    def marginal_bound(self, key: int) -> np.ndarray:
        # the last one computed: marginals shrink as factors join, so a stale one is larger
        return self.marginals.get(key, np.zeros((3, 3)))

    def heading(self, key: int) -> float:
        # dead reckoning's heading: the IMU's, less the bias it estimates with
        # slam.dead_reckoning_bias (a prior's keyframes: their smoothed heading)
        return self.keyframes[key].dr.theta()

    def _compute_marginal(self, key: int) -> None:
        self.marginals[key] = self.backend.marginal(key)
        self._computed[key] = self._loops_joined

    def _refresh_marginals(self, first: int) -> None:
        for k in self.keyframes[max(first, 0):]:
            self._compute_marginal(k.key)

    @property
    def marginals_pending(self) -> bool:
        """Whether old marginals still wait for their recomputation after a loop closure."""
        return self._sweep_next >= 0 or self._sweep_again

    def _sweep_marginals(self) -> bool:
        """One tick's share of the pass over old marginals after a loop closure: the next
        `marginals_per_tick` stale ones (those loop closure read since are current); False
        when no pass is under way."""
        if self._sweep_next < 0 and self._sweep_again:
            self._sweep_next = len(self.keyframes) - 1 - self.cfg.marginals_recent
            self._sweep_again = False
        if self._sweep_next < 0:
            return False
        done = 0
        while self._sweep_next >= 0 and done < self.cfg.marginals_per_tick:
            if self._computed.get(self._sweep_next, 0) < self._loops_joined:
                self._compute_marginal(self._sweep_next)
                done += 1
            self._sweep_next -= 1
        return True

    def _sequential_match(self, key: int, odometry: gtsam.Pose2) -> None:
        cfg = self.cfg
        source = self.keyframes[key].points
        first = max(self.first_key, key - cfg.sequential_keyframes)
        target = self.submap(range(first, key), self.backend.pose(key - 1))
        if len(source) < cfg.icp_min_points or len(target) < cfg.icp_min_points:
            return
        normals, tree = registration.line_normals(target, cfg.normal_neighbors), cKDTree(target)
        match = registration.icp(source, target, _pose(odometry), cfg.icp_max_distance_m,
                                 normals=normals, tree=tree)
        correction = odometry.between(gtsam.Pose2(*match.pose))
        if (match.fitness >= cfg.icp_min_fitness and match.inliers >= cfg.icp_min_points
                and math.hypot(correction.x(), correction.y()) <= cfg.icp_max_correction_m
                and abs(correction.theta()) <= math.radians(cfg.icp_max_correction_deg)):
            self.icp_accepted += 1
            self.backend.add(Factor(kind="icp", keys=(key - 1, key), measurement=match.pose,
                                    covariance=_cov9(self._match_cov(source, target, match,
                                                                     normals, tree))))

    def _match_cov(self, source: np.ndarray, target: np.ndarray, match: registration.Match,
                   normals: np.ndarray | None = None, tree: cKDTree | None = None) -> np.ndarray:
        """Bruce's ICP noise as the floor, plus the match's own (inflated) covariance, which is
        large along the directions a scan pair leaves unconstrained."""
        cfg = self.cfg
        return registration.factor_covariance(source, target, match, cfg.icp_max_distance_m,
                                              cfg.loop_covariance_inflation, cfg.icp_sigmas,
                                              normals, tree, cfg.normal_neighbors)

    # -- outputs

    def _publish(self, kf: Keyframe, out: list[Envelope]) -> None:
        poses = {k.key: _pose(self.backend.pose(k.key)) for k in self.keyframes}
        # keyframes the optimiser moved carry their submaps along: the deformable map
        self.occupancy.move({k: p for k, p in poses.items() if k in self.occupancy.placed},
                            self.cfg.occupancy_move_m, math.radians(self.cfg.occupancy_move_deg),
                            budget=self.cfg.occupancy_placements_per_tick)
        self.occupancy.add(kf.key, poses[kf.key], kf.free, kf.hits)
        keys = tuple(poses)
        graph = PoseGraph(
            keys=keys, stamps_ns=tuple(k.stamp_ns for k in self.keyframes),
            poses=tuple(poses[k] for k in keys),
            covariances=tuple(self._cov_tuple(k) for k in keys),
            factors=tuple(self.backend.factors), loops_rejected=self.loops.rejected)
        stamp = kf.stamp_ns
        topic, message = self.graph_sender.message(graph)
        out.append(Envelope.wrap(topic, stamp, message))
        out.append(Envelope.wrap(topics.SLAM_SCAN, stamp, KeyframeScan(
            stamp, kf.key, poses[kf.key], kf.points.astype(np.float32))))
        self._publish_occupancy(stamp, out)

    def _publish_occupancy(self, stamp_ns: int, out: list[Envelope]) -> None:
        """The grid's changes since the last message: whole or a patch (`update`)."""
        whole, grid = self.occupancy.update(stamp_ns, self.cfg.occupancy_whole_every)
        out.append(Envelope.wrap(topics.SLAM_OCCUPANCY if whole else topics.SLAM_OCCUPANCY_PATCH,
                                 stamp_ns, grid))

    def _cov_tuple(self, key: int) -> tuple[float, ...]:
        """Keyframe `key`'s marginal as the message's 9 floats, made again only when the
        marginal was recomputed (the arrays are replaced, never changed in place)."""
        cov = self.marginals[key]
        held = self._cov_tuples.get(key)
        if held is None or held[0] is not cov:
            held = self._cov_tuples[key] = (cov, _cov9(cov))
        return held[1]

    def _pose_estimate(self) -> PoseEstimate | None:
        if len(self.keyframes) == self.first_key:
            return None
        last = self.keyframes[-1]
        kf_pose = self.backend.pose(last.key)
        delta = last.dr.between(gtsam.Pose2(*self.dr.pose))
        now = kf_pose.compose(delta)
        # uncertainty: the keyframe's marginal carried forward, plus odometry noise for the
        # distance dead-reckoned since (the odometry sigmas are per keyframe_distance_m)
        cov_kf = world_covariance(kf_pose, self.marginals.get(last.key, np.zeros((3, 3))))
        c, s = math.cos(kf_pose.theta()), math.sin(kf_pose.theta())
        dx, dy = delta.x(), delta.y()
        J = np.array([[1.0, 0.0, -(s * dx + c * dy)], [0.0, 1.0, c * dx - s * dy], [0, 0, 1.0]])
        frac = min(1.0, math.hypot(dx, dy) / self.cfg.keyframe_distance_m)
        odo = world_covariance(kf_pose, self._odo_cov * frac)
        cov = J @ cov_kf @ J.T + odo
        return PoseEstimate(x_m=now.x(), y_m=now.y(), yaw_rad=now.theta(), covariance=_cov9(cov))

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        out: list[Envelope] = []
        keyframes = len(self.keyframes)
        for env in inbox:
            if env.topic == topics.DVL:
                m = env.decode()
                self.dr.on_dvl(env.stamp_ns, m.u_mps, m.v_mps)
            elif env.topic == topics.IMU:
                m = env.decode()
                self.dr.on_imu(m.yaw_rad, m.yaw_rate_radps)
                if self.ahrs is not None:
                    self.ahrs.on_imu(env.stamp_ns, m.yaw_rad, m.yaw_rate_radps)
            elif env.topic == topics.SONAR:
                self._on_sonar(env, out)
        if len(self.keyframes) == keyframes:
            wall0 = time.perf_counter()
            if self.loops.step():
                out.append(Envelope.wrap(topics.timing(self.name), t_ns,
                                         Timing(name="loop", wall_s=time.perf_counter() - wall0)))
            wall0 = time.perf_counter()
            if self.occupancy.work(self.cfg.occupancy_placements_per_tick):
                if not self.occupancy.pending:  # the moved map, as soon as it is whole
                    self._publish_occupancy(t_ns, out)
                out.append(Envelope.wrap(topics.timing(self.name), t_ns, Timing(
                    name="map_moves", wall_s=time.perf_counter() - wall0)))
            wall0 = time.perf_counter()
            if self._sweep_marginals():
                out.append(Envelope.wrap(topics.timing(self.name), t_ns, Timing(
                    name="marginals", wall_s=time.perf_counter() - wall0)))
        estimate = self._pose_estimate()
        if estimate is not None:
            out.append(Envelope.wrap(topics.SLAM_POSE, t_ns, estimate))
        return out
