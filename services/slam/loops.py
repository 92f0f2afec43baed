"""Loop closure: which old keyframes a new one may have revisited, whether its scan really matches
theirs, and which of the verified matches enter the graph (PCM).

The SLAM core drives a `LoopCloser` through three calls:

* `propose(key, view)` after keyframe `key` joined the graph: its candidates are queued. An old
  keyframe is a candidate when the two estimates are closer than `search_radius_m` plus
  `gate_sigmas` standard deviations of their position marginals (Bruce gates by the marginals
  the same way), similar in heading (a forward-looking sonar sees the same faces only from
  similar headings), and at least `min_separation` keyframes back;
* `step()` once per tick between keyframes: one stage of one verification (sampled search,
  target normals, ICP, each restart, the rival test, the covariance), so that no tick carries a
  whole loop search;
* `finish(key, view)` at the next keyframe: the stages left over, then PCM over the verified
  matches; it returns the loops to add.

The graph does not change between `propose` and `finish`, so the stages see what they would
have seen at once: how the ticks divide the work never changes the result.

Verification of a match (source: the new keyframe and `source_keyframes` before it; target:
`submap_keyframes` either side of the old one):

1. sampled search over +-3 sigma of the two marginals (at least `search_m`, at most
   `search_max_m`) around the estimate's relative position and the IMU's relative heading,
   then ICP with that heading as a prior (sigma `heading_sigma_rad`);
2. overlap: `min_fitness` of the source within the correspondence distance; and
   `min_same_side` of the matched points seen from the same side of their surface by both
   sensors (one face of a pier laid on the other fits, but cannot have been seen so);
3. the directions the match fixes (`registration.constrained_directions`): a straight wall fixes
   the offset across it and the heading, not the position along it (the tests below judge
   along this direction);
4. repeatability: ICP restarted `restart_m` away must come back to the match, measured along the
   fixed directions only (`registration.restart_ends`, `returns_to`); with `restart_rad` > 0,
   also from the match turned by +-`restart_rad` with no heading prior
   (`registration.heading_restart_checks`:
   structure seen from far off fits a valley of heading and offset together, where the IMU's
   heading prior, biased by a few degrees between visits, picks the end);
5. uniqueness: no rival alignment, offset by at least `rival_exclude_m` along a fixed direction
   and within 3 sigma, fits as well (`registration.rival_ratio`): a trestle's piles repeat; a
   match that fixes one direction only must be unique over `rival_max_m` whatever the sigma
   (parallel faces: the finger docks of a marina's slips); with `rival_in_view`, a rival is
   scored only on the source points it lays where the target's sonar looked
   (`registration.Seen`), so that structure one period away is a rival even where the shifted
   source hangs off the end of the target's view;
6. the loop factor: the match's covariance (inflated, plus the ICP noise floor) along the fixed
   directions; along a free one the measurement is the estimate's own and its sigma is
   `free_sigma_m`, so the factor says nothing there. A match of one wall measures across the
   wall itself (`registration.wall_direction`): the direction of step 3 is tilted by the
   normals' noise, and the estimate's offset kept along a tilted free direction would move the
   factor across the wall.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import Protocol

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from vmnav.services.slam import registration
from vmnav.services.slam.pcm import LoopCandidate, consistent, max_clique
from vmnav.shared.config import SlamConfig, SonarConfig

Pose = tuple[float, float, float]
# a stale marginal (services/slam/core.py) can be a little smaller than the current one where the
# graph was relinearised since (under 1 % in the marina's exploration): the gate by the bound
# widens it by this
BOUND_MARGIN = 1.05


class GraphView(Protocol):
    """What loop closure reads of the SLAM state."""

    first_key: int  # keyframes before it come from a prior exploration

    def pose(self, key: int) -> gtsam.Pose2: ...

    def marginal(self, key: int) -> np.ndarray: ...  # body-frame 3x3

    def marginal_bound(self, key: int) -> np.ndarray: ...  # at least as large, cheaper

    def heading(self, key: int) -> float: ...  # the keyframe's heading as the IMU measured it

    def submap(self, keys: range, frame: gtsam.Pose2) -> np.ndarray: ...


@dataclass(frozen=True)
class LoopParams:
    """Loop-closure parameters; `from_config` names the SlamConfig field each comes from."""

    search_radius_m: float
    gate_sigmas: float
    min_separation: int
    candidates: int
    max_heading_rad: float
    submap_keyframes: int
    source_keyframes: int
    heading_sigma_rad: float
    point_sigma_m: float
    icp_max_distance_m: float
    refine_distance_m: float
    normal_neighbors: int
    coarse_points: int
    restart_m: float
    restart_rad: float
    restart_one_direction: bool
    max_spread_m: float
    degenerate_ratio: float
    free_sigma_m: float
    search_m: float
    search_max_m: float
    search_step_m: float
    search_rad: float
    search_step_rad: float
    inlier_m: float
    rival_max_m: float
    rival_exclude_m: float
    max_rival_ratio: float
    min_fitness: float
    min_points: int
    min_same_side: float
    covariance_inflation: float
    floor_sigmas: tuple[float, float, float]
    odometry_sigmas: tuple[float, float, float]
    pcm_chi2: float
    pcm_min_clique: int
    pcm_window: int
    spread_over_ticks: bool = True
    rival_in_view: bool = False
    rival_min_overlap: float = 0.5
    sonar_range_m: float = 30.0
    sonar_half_aperture_rad: float = math.radians(65.0)

    @classmethod
    def from_config(cls, cfg: SlamConfig, sonar: SonarConfig | None = None) -> LoopParams:
        """`sonar`: the sonar's range and aperture (where a keyframe's view ends, for the
        uniqueness test in view); the paper's 30 m and +-65 deg without it."""
        sonar = sonar or SonarConfig()
        return cls(
            search_radius_m=cfg.loop_search_radius_m, gate_sigmas=cfg.loop_gate_sigmas,
            min_separation=cfg.loop_min_separation, candidates=cfg.loop_candidates,
            max_heading_rad=math.radians(cfg.loop_max_heading_deg),
            submap_keyframes=cfg.loop_submap_keyframes,
            source_keyframes=cfg.loop_source_keyframes,
            heading_sigma_rad=math.radians(cfg.loop_heading_sigma_deg),
            point_sigma_m=cfg.loop_point_sigma_m, icp_max_distance_m=cfg.icp_max_distance_m,
            refine_distance_m=cfg.loop_refine_distance_m, normal_neighbors=cfg.normal_neighbors,
            coarse_points=cfg.loop_coarse_points, restart_m=cfg.loop_restart_m,
            restart_rad=math.radians(cfg.loop_restart_deg),
            restart_one_direction=cfg.loop_restart_one_direction,
            max_spread_m=cfg.loop_max_spread_m, degenerate_ratio=cfg.loop_degenerate_ratio,
            free_sigma_m=cfg.loop_free_sigma_m, search_m=cfg.loop_search_m,
            search_max_m=cfg.loop_search_max_m, search_step_m=cfg.loop_search_step_m,
            search_rad=math.radians(cfg.loop_search_deg),
            search_step_rad=math.radians(cfg.loop_search_step_deg),
            inlier_m=cfg.loop_inlier_m, rival_max_m=cfg.loop_rival_max_m,
            rival_exclude_m=cfg.loop_rival_exclude_m, max_rival_ratio=cfg.loop_max_rival_ratio,
            min_fitness=cfg.loop_min_fitness, min_points=cfg.loop_min_points,
            min_same_side=cfg.loop_min_same_side,
            covariance_inflation=cfg.loop_covariance_inflation, floor_sigmas=cfg.loop_sigmas,
            odometry_sigmas=cfg.odometry_sigmas, pcm_chi2=cfg.pcm_chi2,
            pcm_min_clique=cfg.pcm_min_clique, pcm_window=cfg.pcm_window,
            spread_over_ticks=cfg.loop_spread_over_ticks,
            rival_in_view=cfg.loop_rival_in_view, rival_min_overlap=cfg.loop_rival_min_overlap,
            sonar_range_m=sonar.range_max_m, sonar_half_aperture_rad=math.radians(
                max(abs(sonar.aperture_min_deg), abs(sonar.aperture_max_deg))))


def _xy_sigma(cov: np.ndarray) -> float:
    """The largest position standard deviation of a 3x3 pose covariance (any frame)."""
    return math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(cov)[:2, :2]).max()), 0.0))


def to_tangent(cov_params: np.ndarray, theta: float) -> np.ndarray:
    """A relative pose's covariance from its parameters (x, y in the target frame, theta) to
    GTSAM's Pose2 tangent space at the pose, whose translation is in the source frame."""
    c, s = math.cos(theta), math.sin(theta)
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return A @ cov_params @ A.T


# A wall's own direction that turns more than this from the information's (heading
# marginalised) is not the noise's tilt (a few degrees to 15 measured) but the heading coupling
# them: the information's direction is kept.
WALL_TURN_MAX_RAD = math.radians(30.0)


def one_direction_position(match_xy: Sequence[float], estimate_xy: Sequence[float],
                           fixed: np.ndarray) -> np.ndarray:
    """The loop's position for a match that fixes one direction (`fixed`, a unit row): the
    match's offset along that direction, the estimate's along the one it leaves free."""
    u = np.asarray(fixed, dtype=float).reshape(2)
    m, e = np.asarray(match_xy, dtype=float), np.asarray(estimate_xy, dtype=float)
    return e + ((m - e) @ u) * u


class LoopCloser:
    """Loop candidates, their verification one stage at a time, and PCM (module docstring)."""

    def __init__(self, params: LoopParams) -> None:
        self.p = params
        self._odo_cov = np.diag(np.square(params.odometry_sigmas))
        self.candidates: list[LoopCandidate] = []  # verified, waiting for PCM partners
        self.accepted: list[LoopCandidate] = []
        self.rejected = 0  # counted at PCM, whatever the ticks did
        self.proposed = 0
        self._jobs: list[Generator[None, None, LoopCandidate | None]] = []
        self._verified: list[LoopCandidate] = []
        self._ambiguous = 0
        # (new key, old key, how its verification ended: "verified" or the test it failed;
        # "queued" until it ends), for whoever asks why a revisit closed no loop (vmnav loops
        # --why, tests)
        self.outcomes: list[tuple[int, int, str]] = []

    # -- the three calls of the SLAM core

    def propose(self, key: int, view: GraphView) -> None:
        """Queue the verification of keyframe `key`'s loop candidates."""
        p = self.p
        here = view.pose(key)
        first = max(view.first_key, key - p.source_keyframes)
        source = view.submap(range(first, key + 1), here)
        if len(source) < p.min_points:
            return
        sigma_here = _xy_sigma(view.marginal(key))
        near: list[tuple[float, int]] = []
        for j in range(0, key - p.min_separation + 1):
            old = view.pose(j)
            if abs(old.between(here).theta()) > p.max_heading_rad:
                continue
            dist = float(np.hypot(*(old.translation() - here.translation())))
            if dist <= p.search_radius_m:
                near.append((dist, j))
                continue
            # the gate by the bound first (with a margin for relinearisation), so that the
            # marginal itself is read only where the gate may admit the keyframe
            if dist > p.search_radius_m + BOUND_MARGIN * p.gate_sigmas * math.hypot(
                    sigma_here, _xy_sigma(view.marginal_bound(j))):
                continue
            gate = p.search_radius_m + p.gate_sigmas * math.hypot(
                sigma_here, _xy_sigma(view.marginal(j)))
            if dist <= gate:
                near.append((dist, j))
        chosen: list[int] = []
        for _, j in sorted(near):
            if len(chosen) == p.candidates:
                break
            # a neighbour of a chosen old keyframe has nearly the same target submap: the same
            # evidence again, for the same price
            if all(abs(j - c) > p.submap_keyframes for c in chosen):
                chosen.append(j)
                self.proposed += 1
                self.outcomes.append((key, j, "queued"))
                self._jobs.append(self._verify(len(self.outcomes) - 1, key, j, source, view))
        if not p.spread_over_ticks:
            while self.step():
                pass

    def step(self) -> bool:
        """One stage of the queued verifications; False when nothing is queued."""
        if not self._jobs:
            return False
        try:
            next(self._jobs[0])
        except StopIteration as done:
            self._jobs.pop(0)
            if done.value is not None:
                self._verified.append(done.value)
        return True

    def finish(self, key: int, view: GraphView) -> list[LoopCandidate]:
        """The stages left over, then PCM at keyframe `key`: the loops to add to the graph."""
        while self.step():
            pass
        self.candidates += self._verified
        self.rejected += self._ambiguous
        self._verified, self._ambiguous = [], 0
        return self._pcm(key, view)

    # -- verification

    def _ended(self, row: int, outcome: str) -> None:
        """Record how the verification of `outcomes[row]` ended."""
        key, j, _ = self.outcomes[row]
        self.outcomes[row] = (key, j, outcome)

    def _verify(self, row: int, key: int, j: int, source: np.ndarray, view: GraphView
                ) -> Generator[None, None, LoopCandidate | None]:
        """Verify the match of keyframe `key`'s source to old keyframe `j`, yielding between
        stages; how it ends goes to `outcomes[row]`."""
        p = self.p
        old = view.pose(j)
        span = p.submap_keyframes
        # the target stays within j's own run (prior or mission)
        lo, hi = (0, view.first_key) if j < view.first_key else (view.first_key, key)
        target_keys = range(max(lo, j - span), min(hi, key - p.min_separation + 1, j + span + 1))
        target = view.submap(target_keys, old)
        if len(target) < p.min_points:
            return self._ended(row, "target points")
        # the position from the estimate; the relative heading from dead reckoning, whose
        # heading is the IMU's and absolute (its bias, where not estimated, wanders by about
        # heading_sigma between visits), where the estimate's heading random-walks with the
        # odometry's and ICP's between loops
        rel = old.between(view.pose(key))
        guess: Pose = (float(rel.x()), float(rel.y()),
                       math.remainder(view.heading(key) - view.heading(j), math.tau))
        three_sigma = 3.0 * math.hypot(_xy_sigma(view.marginal(j)), _xy_sigma(view.marginal(key)))
        half_m = float(np.clip(three_sigma, p.search_m, p.search_max_m))
        start, _ = registration.sampled_search(
            source, target, guess, half_m, p.search_step_m, p.search_rad, p.search_step_rad,
            p.inlier_m)
        yield
        normals, tree = registration.line_normals(target, p.normal_neighbors), cKDTree(target)
        yield
        # the relative heading as a prior: weight = (point variance x inflation) / heading var
        weight = p.point_sigma_m**2 * p.covariance_inflation / p.heading_sigma_rad**2
        thin = registration.thin(source, p.coarse_points)

        def align(pose: Pose, refine_with: np.ndarray = thin) -> registration.Match:
            """ICP at the wide correspondence distance on a thinned source, refined at the
            tight one (on the full source for the match, thinned for restarts). The prior's
            weight is per point, so it scales with the points used."""
            m = registration.icp(thin, target, pose, p.icp_max_distance_m,
                                 heading_prior=(guess[2], weight * len(thin) / len(source)),
                                 normals=normals, tree=tree)
            return registration.icp(refine_with, target, m.pose, p.refine_distance_m,
                                    heading_prior=(guess[2],
                                                   weight * len(refine_with) / len(source)),
                                    normals=normals, tree=tree)

        match = align(start, source)
        match = registration.score(source, target, match.pose, p.icp_max_distance_m, tree)
        if match.fitness < p.min_fitness or match.inliers < p.min_points:
            return self._ended(row, "fitness")
        if registration.same_side_share(source, target, match.pose, p.icp_max_distance_m,
                                        normals, tree) < p.min_same_side:
            self._ambiguous += 1
            return self._ended(row, "same side")
        fixed = registration.constrained_directions(
            source, target, match.pose, p.icp_max_distance_m, normals, tree, p.degenerate_ratio,
            heading_weight=weight)
        yield  # the match on the whole source is a stage of its own, the restarts one each
        # repeatability along the fixed directions: from starts around the match, ICP must come
        # back to it (an arc of a pen: where ICP ends depends on where it starts)
        ends = []
        for end in registration.restart_ends(align, match.pose, p.restart_m):
            yield
            ends.append(end)
            if not registration.returns_to(end, match.pose, p.max_spread_m, fixed) \
                    and not (p.restart_one_direction and len(fixed) == 2):
                self._ambiguous += 1
                return self._ended(row, "restarts")
        if not all(registration.returns_to(e, match.pose, p.max_spread_m, fixed) for e in ends):
            # a match that fixes both directions by its information but comes back along one
            # only (a quay wall with a dock's ends along it: the ends pull weakly, and ICP slides
            # between them): judged, and measured, along that one direction
            fixed = registration.strongest_direction(
                source, target, match.pose, p.icp_max_distance_m, normals, tree,
                heading_weight=weight)
            if not all(registration.returns_to(e, match.pose, p.max_spread_m, fixed)
                       for e in ends):
                self._ambiguous += 1
                return self._ended(row, "restarts")
        # the same in heading, on the points alone: turned either way and aligned with no
        # heading prior, the match must come back along the fixed directions (a wall seen from
        # far off fits a valley of heading and offset together; the prior picks its end)
        if p.restart_rad > 0:
            for agrees in registration.heading_restart_checks(
                    thin, target, match.pose, p.restart_rad, p.icp_max_distance_m,
                    p.refine_distance_m, p.max_spread_m, fixed, normals, tree):
                yield
                if not agrees:
                    self._ambiguous += 1
                    return self._ended(row, "heading restarts")
        yield
        # uniqueness: within the region the estimate allows (3 sigma), no rival alignment
        # along the fixed directions as good (repeated structure: only the prior picks)
        rival_m = float(np.clip(three_sigma, p.search_m, p.rival_max_m))
        if len(fixed) < 2:
            # a match of parallel faces only: where the estimate is off by more than its
            # marginal says, the wrong face of a row of parallel ones fits just as well, and
            # nothing else in the scan tells them apart: it must be unique over the widest window
            rival_m = p.rival_max_m
        seen = None
        if p.rival_in_view:
            fans = [old.between(view.pose(k)) for k in target_keys]
            seen = registration.Seen(np.array([(f.x(), f.y(), f.theta()) for f in fans]),
                                     p.sonar_range_m, p.sonar_half_aperture_rad,
                                     p.rival_min_overlap)
        if registration.rival_ratio(source, target, match.pose, rival_m, p.search_step_m,
                                    p.refine_distance_m, p.rival_exclude_m,
                                    directions=fixed, seen=seen) > p.max_rival_ratio:
            self._ambiguous += 1
            return self._ended(row, "rivals")
        yield
        # the tests above judge along the information's direction; the factor measures across
        # the wall itself (`registration.wall_direction`)
        z, cov = self._measurement(source, target, match, guess,
                                   self._across_wall(source, target, match, fixed, normals, tree),
                                   normals, tree)
        self._ended(row, "verified")
        return LoopCandidate(key, j, gtsam.Pose2(*z), cov, key)

    def _across_wall(self, source: np.ndarray, target: np.ndarray, match: registration.Match,
                     fixed: np.ndarray, normals: np.ndarray, tree: cKDTree) -> np.ndarray:
        """The directions the loop factor measures: `fixed` when it holds both; a single one
        is taken across the wall the match lies on (`registration.wall_direction`)."""
        if len(fixed) == 2:
            return fixed
        return registration.wall_direction(source, target, match.pose,
                                           self.p.icp_max_distance_m, normals, tree, fixed,
                                           WALL_TURN_MAX_RAD)

    def _measurement(self, source: np.ndarray, target: np.ndarray, match: registration.Match,
                     guess: Pose, fixed: np.ndarray, normals: np.ndarray, tree: cKDTree
                     ) -> tuple[Pose, np.ndarray]:
        """The loop factor's measurement and covariance (GTSAM tangent space): the match along
        the directions it fixes; along a free direction the estimate's own relative position
        with sigma `free_sigma_m`."""
        p = self.p
        cov = registration.factor_covariance(source, target, match, p.icp_max_distance_m,
                                             p.covariance_inflation, p.floor_sigmas, normals, tree)
        x, y, th = match.pose
        if len(fixed) < 2:
            free = np.array([-fixed[0][1], fixed[0][0]])
            x, y = one_direction_position((x, y), guess[:2], fixed)
            # the free direction carries no information: replace its variance (and its
            # correlations) by free_sigma_m^2
            P = np.eye(3)
            P[:2, :2] -= np.outer(free, free)
            cov = P @ cov @ P.T
            cov[:2, :2] += p.free_sigma_m**2 * np.outer(free, free)
        return (float(x), float(y), th), to_tangent(cov, th)

    # -- PCM

    def _pcm(self, key: int, view: GraphView) -> list[LoopCandidate]:
        """The pending candidates that belong to the largest consistent set."""
        p = self.p
        expired = [c for c in self.candidates if key - c.born > p.pcm_window]
        self.rejected += len(expired)
        self.candidates = [c for c in self.candidates if key - c.born <= p.pcm_window]
        if not self.candidates:
            return []
        pool = self.candidates + self.accepted[-p.pcm_window:]
        n = len(pool)
        adjacent = np.zeros((n, n), dtype=bool)
        for a in range(n):
            for b in range(a + 1, n):
                ok = consistent(pool[a], pool[b], view.pose, self._odo_cov, p.pcm_chi2)
                adjacent[a, b] = adjacent[b, a] = ok
        clique = max_clique(n, adjacent)
        new = [pool[i] for i in clique if i < len(self.candidates)]
        # loops of one new keyframe to neighbouring old ones are one piece of evidence, not many
        if len({pool[i].i for i in clique}) < p.pcm_min_clique or not new:
            return []
        self.accepted += new
        self.candidates = [c for c in self.candidates if c not in new]
        return new
