"""The planner service: receding-horizon planning under uncertainty (paper Sec. IV-B, IV-C).

inputs:  slam/pose, slam/occupancy and its patches, map/virtual, mission/goal, and what the
         strategy requires besides (`em`: slam/graph and its patches)
outputs: planner/candidates, planner/path (per replan), planner/timing

Once it holds a goal, a pose, an occupancy map and what its strategy requires (`vm`: the
virtual map; `em`: the SLAM graph), it grows the roadmap (once per mission), then replans:

  1. A* from the estimated position to the goal: the shortest path (keeping the clearance,
     except within it of the vehicle and, when no other path exists, of the goal: a goal that
     the current map puts within the clearance of a wall is approached, one inside a wall is
     a failure);
  2. actions: N_sd shortest-distance targets along it, N_pr place-revisiting targets (Alg. 1);
  3. candidate paths: A* from the position through each action's target to the goal; for the
     strategies that search (`vm-rel-search`, `vm-heading-rel-search`), also the roadmap path
     that maximises their utility, followed for d_sd (search.py);
  4. the strategy scores every candidate over the whole path and picks the best;
  5. the vehicle follows the chosen path to its target (`planner/path`), and the planner replans
     when the estimate comes within `waypoint_tolerance_m` of it (having first been farther:
     a path may double back past its own waypoint), or when a new occupancy map blocks the
     path ahead; the last path ends at the goal.

Nothing here reads a clock except for `planner/timing`; the roadmap and the k-means are seeded.
A replan that cannot go on raises a `PlanningError` (failures.py); the planner publishes it as a
path of kind "none" with the failure's code and reason, and stops.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from vmnav.services.planner import actions as act
from vmnav.services.planner.failures import (
    GoalOccupied,
    GoalOutsideMap,
    NoPathFound,
    PlanningError,
    StartOccupied,
    TooManyReplans,
)
from vmnav.services.planner.roadmap import ClearanceMap, Roadmap, build_prm, polyline_samples
from vmnav.services.planner.search import UtilitySearch
from vmnav.services.planner.strategies import Beliefs, Strategy, choose, searchable
from vmnav.services.planner.utility import CostMap, compile_kernel
from vmnav.shared import graph_feed, occupancy_feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import PlannerConfig
from vmnav.shared.messages import (
    Candidate,
    Candidates,
    Goal,
    OccupancyGrid,
    PlannedPath,
    PoseEstimate,
    PoseGraph,
    Timing,
)


@dataclass(frozen=True)
class Option:
    """One candidate of a replan: its action, the whole path it is scored on (vehicle, target,
    goal), the part the vehicle follows (vehicle to target), and whether the target is the
    goal."""

    action: act.Action
    path: np.ndarray
    followed: np.ndarray
    final: bool


@dataclass
class Stopwatch:
    """Wall times of a replan's parts, summed per name: the only clock the planner reads. For
    the names in `cpu`, also this thread's CPU time (`<name>_cpu`): on a shared machine the
    wall time of one evaluation says more about the neighbours than about the planner."""

    cpu: tuple[str, ...] = ("utility",)
    totals: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def time(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - t0
            if name in self.cpu:
                key = f"{name}_cpu"
                self.totals[key] = self.totals.get(key, 0.0) + time.thread_time() - c0

    def envelopes(self, topic: str, t_ns: int) -> list[Envelope]:
        return [Envelope.wrap(topic, t_ns, Timing(name=n, wall_s=s))
                for n, s in self.totals.items()]


@dataclass
class Current:
    waypoint: np.ndarray
    path: np.ndarray  # what the vehicle follows: from the replan's position to the waypoint
    final: bool  # the waypoint is the goal
    goal_within_clearance: bool = False  # planned to a goal within the clearance of a wall
    # the estimate has been farther than planner.waypoint_tolerance_m from the waypoint since
    # the replan: a path that doubles back (out of a corner, round a wall's end) may start
    # within the tolerance of its own waypoint, which is then reached on the way back only
    left: bool = True


def _xy(p: np.ndarray) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f})"


def occupied_points(clearance: ClearanceMap, cell_m: float) -> np.ndarray:
    """Centres of `cell_m` cells holding at least one occupied occupancy cell."""
    i, j = np.nonzero(clearance.obstacle)
    if len(i) == 0:
        return np.zeros((0, 2))
    xy = clearance.origin + (np.column_stack([j, i]) + 0.5) * clearance.res
    cells = np.unique(np.floor(xy / cell_m).astype(np.int64), axis=0)
    return (cells + 0.5) * cell_m


BASE_INPUTS = (topics.SLAM_POSE, *occupancy_feed.TOPICS, topics.VIRTUAL_MAP, topics.GOAL)


class Planner:
    def __init__(self, name: str, cfg: PlannerConfig, strategy: Strategy,
                 bounds_m: tuple[float, float, float, float], seed: int) -> None:
        self.name, self.cfg, self.strategy = name, cfg, strategy
        self.bounds, self.seed = bounds_m, seed
        # subscribe to what the strategy requires only when it does
        # a strategy that requires slam/graph follows its patches too
        required = [f for t in strategy.requires
                    for f in (graph_feed.TOPICS if t == topics.SLAM_GRAPH else (t,))]
        self.inputs = BASE_INPUTS + tuple(dict.fromkeys(t for t in required
                                                        if t not in BASE_INPUTS))
        self.outputs = (topics.CANDIDATES, topics.PATH, topics.timing(name))
        self.graph: PoseGraph | None = None
        self.goal: Goal | None = None
        self.pose: PoseEstimate | None = None
        self.occupancy: OccupancyGrid | None = None
        self.costmap: CostMap | None = None
        self.roadmap: Roadmap | None = None
        self.base: ClearanceMap | None = None  # the occupancy map at planner.clearance_m
        self.clearance: ClearanceMap | None = None  # ... at the clearance the plan keeps
        self.current: Current | None = None
        self.visited: list[np.ndarray] = []
        self.replans = 0
        self.finished = False
        self._fresh_map = False
        self.search = UtilitySearch() if searchable(strategy) is not None else None

    def set_goal(self, goal: Goal) -> None:
        """Plan to `goal` from now on: what the planner held for a goal before (the path it
        follows, the places it revisited, a failure) goes; the roadmap and the maps stay."""
        self.goal = goal
        self.current, self.finished, self.visited = None, False, []

    # -- the step

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            if env.topic == topics.SLAM_POSE:
                self.pose = env.decode()
            elif env.topic in occupancy_feed.TOPICS:
                self.occupancy = occupancy_feed.follow(self.occupancy, env)
                self._fresh_map = True
            elif env.topic == topics.VIRTUAL_MAP:
                self.costmap = CostMap(env.decode())
            elif env.topic == topics.GOAL:
                self.set_goal(env.decode())
            elif env.topic in graph_feed.TOPICS:
                self.graph = graph_feed.follow(self.graph, env)
        if self.finished or self.goal is None or self.pose is None or self.occupancy is None:
            return []
        have = {topics.VIRTUAL_MAP: self.costmap is not None,
                topics.SLAM_GRAPH: self.graph is not None}
        if not all(have.get(t, True) for t in self.strategy.requires):
            return []
        out: list[Envelope] = []
        try:
            blocked = self._update_map(t_ns, out)
            trigger = self._replan_due(blocked)
            if trigger:
                self._replan(t_ns, trigger, out)
        except PlanningError as exc:
            self.finished = True
            out.append(Envelope.wrap(topics.PATH, t_ns, PlannedPath(
                replan=self.replans, kind="none", waypoint=(0.0, 0.0), path=(), reason=str(exc),
                failure=exc.code)))
        return out

    # -- the map and the roadmap

    def _update_map(self, t_ns: int, out: list[Envelope]) -> bool:
        """Take a new occupancy map; True when it blocks the path ahead."""
        if not self._fresh_map:
            return False
        self._fresh_map = False
        cfg = self.cfg
        assert self.occupancy is not None and self.goal is not None
        if self.base is None:
            # distances kept up to the widest clearance a replan may try
            reach = self.widest_clearance_m + self.occupancy.resolution_m
            self.base = ClearanceMap(self.occupancy, cfg.occupied_percent, cfg.clearance_m,
                                     self.bounds, reach)
        else:
            self.base = self.base.updated(self.occupancy)
        level = self.clearance.clearance_m if self.clearance is not None else cfg.clearance_m
        self.clearance = self.base.widened(level)
        if self.roadmap is None:
            self._check_ends()
            compile_kernel()  # here, not in the first replan's utility evaluation time
            compile_strategy = getattr(self.strategy, "compile_kernels", None)
            if compile_strategy is not None:  # a strategy's own (em's map builder)
                compile_strategy()
            watch = Stopwatch()
            with watch.time("roadmap"):
                xy, edges = build_prm(self.clearance, cfg.roadmap_milestones,
                                      cfg.roadmap_neighbors, self.seed, cfg.edge_step_m,
                                      cfg.roadmap_star)
                self.roadmap = Roadmap(xy, edges, cfg.edge_step_m, cfg.connect_neighbors)
            out += watch.envelopes(topics.timing(self.name), t_ns)
        self.roadmap.update(self.clearance)
        return self._path_blocked()

    def _check_ends(self) -> None:
        assert self.goal is not None and self.pose is not None and self.clearance is not None
        goal = np.array([self.goal.x_m, self.goal.y_m])
        x0, y0, x1, y1 = self.bounds
        if not (x0 <= goal[0] <= x1 and y0 <= goal[1] <= y1):
            raise GoalOutsideMap(f"the goal {_xy(goal)} is outside the map "
                                f"({x0:g}..{x1:g} m by {y0:g}..{y1:g} m)")
        if not self.clearance.free(goal[None], clearance=False)[0]:
            raise GoalOccupied(f"the goal {_xy(goal)} lies inside an obstacle of the occupancy "
                               "map")
        here = np.array([self.pose.x_m, self.pose.y_m])
        if not self.clearance.free(here[None], clearance=False)[0]:
            raise StartOccupied(f"the vehicle's estimated position {_xy(here)} lies outside the "
                                "map or inside an obstacle of the occupancy map")

    def _path_blocked(self) -> bool:
        """Is the followed path, from the vehicle on, blocked by the current map?"""
        if self.current is None or self.clearance is None or self.pose is None:
            return False
        pts = polyline_samples(self.current.path, self.cfg.edge_step_m)
        here = np.array([self.pose.x_m, self.pose.y_m])
        d = np.hypot(*(pts - here).T)
        ahead = pts[int(np.argmin(d)):]
        # the vehicle's own surroundings may be within the clearance of a wall it just saw
        ahead = ahead[~self.clearance.near_end(ahead, here)]
        if self.current.goal_within_clearance:  # and so may the goal's: obstacles only there
            assert self.goal is not None
            near_goal = self.clearance.near_end(ahead, np.array([self.goal.x_m, self.goal.y_m]))
            if not self.clearance.free(ahead[near_goal], clearance=False).all():
                return True
            ahead = ahead[~near_goal]
        return bool(len(ahead)) and not bool(self.clearance.free(ahead).all())

    # -- replanning

    def _replan_due(self, blocked: bool) -> str:
        """Why to replan now ("start", "blocked", "waypoint"), or "" not to."""
        assert self.pose is not None and self.goal is not None
        here = np.array([self.pose.x_m, self.pose.y_m])
        if self.current is None:
            return "start"
        if blocked:
            return "blocked"
        if self.current.final:
            return ""
        near = self._near(here, self.current.waypoint)
        if not self.current.left:
            self.current.left = not near
            return ""
        return "waypoint" if near else ""

    def _near(self, here: np.ndarray, waypoint: np.ndarray) -> bool:
        return float(np.hypot(*(here - waypoint))) <= self.cfg.waypoint_tolerance_m

    def _replan(self, t_ns: int, trigger: str, out: list[Envelope]) -> None:
        cfg = self.cfg
        assert self.pose is not None and self.goal is not None
        if self.replans >= cfg.max_replans:
            raise TooManyReplans(f"no arrival after {cfg.max_replans} replans "
                                 "(planner.max_replans)")
        watch = Stopwatch()
        with watch.time("replan"):
            beliefs = Beliefs(self.costmap, self.graph, self.occupancy, self.bounds)
            options, within = self._options(watch, beliefs)
            with watch.time("utility"):
                scored = self.strategy.score([o.path for o in options], beliefs)
        best = choose(scored)
        chosen = options[best]
        here = np.array([self.pose.x_m, self.pose.y_m])
        waypoint = np.array(chosen.action.xy)
        # (a path that never leaves the tolerance, shorter than it, is reached at once as ever)
        inside = np.hypot(*(polyline_samples(chosen.followed, cfg.edge_step_m) - waypoint).T)
        self.current = Current(waypoint, chosen.followed, chosen.final, within,
                               left=not self._near(here, waypoint)
                               or bool(inside.max() <= cfg.waypoint_tolerance_m))
        if chosen.action.kind == "pr":
            self.visited.append(np.array(chosen.action.xy))
        self.replans += 1
        cands = tuple(
            Candidate(kind=o.action.kind, waypoint=o.action.xy, heading_rad=o.action.heading_rad,
                      path=tuple(map(tuple, np.round(o.path, 4).tolist())),
                      uncertainty=s.terms.uncertainty, length_m=s.terms.length_m,
                      utility=s.utility)
            for o, s in zip(options, scored, strict=True))
        out.append(Envelope.wrap(topics.CANDIDATES, t_ns, Candidates(
            replan=self.replans, strategy=self.strategy.name, candidates=cands, chosen=best)))
        out.append(Envelope.wrap(topics.PATH, t_ns, PlannedPath(
            replan=self.replans, kind=chosen.action.kind, waypoint=chosen.action.xy,
            path=tuple(map(tuple, np.round(chosen.followed, 4).tolist())), final=chosen.final,
            trigger=trigger)))
        out += watch.envelopes(topics.timing(self.name), t_ns)

    def _options(self, watch: Stopwatch, beliefs: Beliefs) -> tuple[list[Option], bool]:
        """The replan's candidates: the shortest-distance actions along the A* path to the
        goal, then the place-revisiting ones that the roadmap reaches, then the utility
        search's path (for a strategy that searches); and whether they end at a goal within
        the clearance of a wall."""
        cfg = self.cfg
        assert self.pose is not None and self.goal is not None and self.roadmap is not None
        here = np.array([self.pose.x_m, self.pose.y_m])
        goal = np.array([self.goal.x_m, self.goal.y_m])
        assert self.base is not None
        sd = None
        for level in self._levels_kept():
            self.clearance = self.base.widened(level)
            self.roadmap.update(self.clearance)
            with watch.time("astar"):
                sd = self.roadmap.shortest(here, goal, p_clearance=False)
            if sd is not None:
                break
        # Last, a goal that lies within the clearance of a wall (the map as the vehicle sees it
        # now, e.g. a wall mapped where drift put it): the path's last metres need only miss
        # obstacles, as its first do (`ClearanceMap.segment_free`).
        within = sd is None
        if sd is None:
            with watch.time("astar"):
                sd = self.roadmap.shortest(here, goal, p_clearance=False, q_clearance=False)
        if sd is None:
            raise NoPathFound(
                f"no path from {_xy(here)} to the goal {_xy(goal)} through the roadmap "
                f"({len(self.roadmap.xy)} milestones, {cfg.clearance_m:g} m clearance)")
        options: list[Option] = []
        for a in act.shortest_distance_actions(sd.points, cfg.d_sd_m, cfg.n_sd):
            final = a.along_m >= sd.length_m - 1e-9
            options.append(Option(a, sd.points, act.cut_at(sd.points, a.along_m), final))
        with watch.time("actions"):
            revisits = self._place_revisiting(here, sd.points)
        for a in revisits:
            w = np.array(a.xy)
            with watch.time("astar"):
                first = self.roadmap.shortest(here, w, p_clearance=False)
                rest = (self.roadmap.shortest(w, goal, q_clearance=not within)
                        if first is not None else None)
            if first is None or rest is None:
                continue
            options.append(Option(a, np.vstack([first.points, rest.points[1:]]), first.points,
                                  False))
        searched = searchable(self.strategy)
        if self.search is not None and searched is not None:
            with watch.time("search"):
                key, costs = searched.segment_costs(beliefs)
                route = self.search.route(self.roadmap, key, costs, searched.alpha_per_m, here,
                                          goal, p_clearance=False, q_clearance=not within)
            if route is not None:
                xy, heading, _ = act.point_along(route.points, cfg.d_sd_m)
                along = min(cfg.d_sd_m, route.length_m)
                a = act.Action("search", (float(xy[0]), float(xy[1])), heading, along)
                options.append(Option(a, route.points, act.cut_at(route.points, along),
                                      along >= route.length_m - 1e-9))
        return options, within

    @property
    def widest_clearance_m(self) -> float:
        """The widest clearance `clearance_levels` may give."""
        return max(self.cfg.clearance_max_m, self.cfg.clearance_m)

    def clearance_levels(self) -> list[float]:
        """The clearances a replan tries, widest first: planner.clearance_m grown by
        planner.clearance_sigmas standard deviations of the position estimate (at most
        planner.clearance_max_m, in steps of a quarter metre so that it does not change at every
        tick), then halfway down, then planner.clearance_m itself."""
        cfg = self.cfg
        assert self.pose is not None
        cov = np.asarray(self.pose.covariance, dtype=float).reshape(3, 3)[:2, :2]
        sigma = math.sqrt(max(float(np.linalg.eigvalsh(cov).max()), 0.0))
        grown = min(self.widest_clearance_m,
                    cfg.clearance_m + math.ceil(4 * cfg.clearance_sigmas * sigma) / 4)
        levels = [grown, cfg.clearance_m + math.ceil(2 * (grown - cfg.clearance_m)) / 4,
                  cfg.clearance_m]
        return sorted(set(levels), reverse=True)

    def _levels_kept(self) -> list[float]:
        """`clearance_levels`, but a replan toward the same goal first tries the clearance the
        last replan kept when that is wider: the clearance narrows only where the wider one gives
        no path, and widens at once. Otherwise a sigma that rises and falls by a few tenths of a
        metre as the vehicle moves opens and closes a passage at every replan, and the vehicle
        shuttles between the routes on either side of it."""
        levels = self.clearance_levels()
        if self.current is not None and self.clearance is not None:
            kept = self.clearance.clearance_m
            if kept > levels[0]:
                levels.insert(0, kept)
        return levels

    def _place_revisiting(self, here: np.ndarray, sd_path: np.ndarray) -> list[act.Action]:
        cfg = self.cfg
        assert self.clearance is not None and self.roadmap is not None
        if cfg.n_pr == 0 or not self.strategy.uses_revisits:
            return []
        occupied = occupied_points(self.clearance, cfg.cluster_cell_m)
        centres = act.cluster_centres(occupied, cfg.clusters, self.seed)
        xy, heading = act.revisit_circles(centres, cfg.r_pr_m, cfg.circle_samples)
        keep = self.clearance.free(xy)
        for p in [here, *self.visited]:
            keep &= np.hypot(*(xy - p).T) > cfg.revisit_exclusion_m
        xy, heading = xy[keep], heading[keep]
        # reachable: linked to the roadmap component the vehicle is on
        components = self.roadmap.components
        mine = {int(components[n]) for n in self.roadmap.links(here, False)}

        def reachable(i: int) -> bool:
            return bool(mine & {int(components[n]) for n in self.roadmap.links(xy[i])})

        return act.place_revisiting(xy, heading, sd_path, cfg.n_pr, cfg.d_pr_m, reachable)
