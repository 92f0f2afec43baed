"""Loop audit: every accepted loop of a SLAM recording against the recorded truth (`vmnav loops`).

For each loop factor of the final graph:

* its error along the directions it measures (a straight wall's match measures the offset
  across it, not along it: `analysis.loop_error_m`), in metres and in its own sigmas (z);
* its heading error, in degrees and in its own sigma;
* dead reckoning's relative heading between the two keyframes against the truth: the prior the
  loop ICP starts from and is pulled toward (`services/slam/loops.py`). It comes from replaying
  the recorded DVL and IMU through SLAM's own filter (`services/slam/ekf.py`, with the recorded
  config, from the true start pose as SLAM's starts). In a mission, a keyframe of the prior
  takes its heading in the final graph (SLAM takes the prior's smoothed heading);
* the sonar's share: the same match made again with both submaps laid out on the TRUE poses, ICP
  (no heading prior) started from the loop's own measurement. Where it comes back to the truth,
  the points fix what the loop got wrong, and the error was the estimate's (the heading prior,
  the submaps laid out on estimated poses); where it stays near the loop's answer, the points
  themselves leave it free (a match of structure seen from far off fixes its heading weakly,
  and a heading error turns into an offset at that range).

It reads only the recording (truth, DVL, IMU, slam/scan, the last slam/graph) and the config
recorded in it. A mission's recording also holds the prior's keyframes, stamped on the
exploration's clock: the prior's own loops are left to the exploration's audit, and a loop to a
prior keyframe takes that keyframe's truth (and scans) from the prior's recording
(`mission.prior`), or is counted as left out when that recording is not at hand or has no truth.

In a mission, `PriorViews` says how much of the drive could have closed a loop to the prior at
all: how many of its keyframes passed within `slam.loop_search_radius_m` of a prior keyframe, and
how many of those within `slam.loop_max_heading_deg` of its heading, by the final estimates. Only
the latter are loop candidates (a forward-looking sonar sees the same faces only from similar
headings), so a mission near the prior's route but across its headings closes none.

`verifications` answers the other question, why a revisit closed no loop: it re-runs SLAM on the
recording (`shared/offline.py`, the same outputs as the recorded run's) and returns how the
verification of every candidate ended (`LoopCloser.outcomes`: the test it failed, or verified),
with where the vehicle truly was.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vmnav.shared import analysis, graph_feed, topics
from vmnav.shared.config import VmnavConfig
from vmnav.shared.errors import RecordingError
from vmnav.shared.geometry import wrap_angles
from vmnav.shared.prior import load_prior

if TYPE_CHECKING:
    from vmnav.shared.bus import Envelope


def dead_reckoned_headings(run: analysis.RunData, cfg: VmnavConfig,
                            stamps: np.ndarray) -> dict[int, float]:
    """SLAM's dead-reckoned heading at each of `stamps` inside the recording: its filter, built
    as `services/slam/service.py` builds it, fed the recorded DVL and IMU in the order SLAM's
    inbox gives them (stamp, then topic: a DVL sample first on a tie), read after the last
    sample at or before each stamp (a keyframe's sonar image comes after both on a tie)."""
    from vmnav.services.slam.ekf import DeadReckoning

    if not len(run.truth.stamps_ns) or not len(run.dvl):
        return {}
    dr = DeadReckoning.from_config((*map(float, run.truth.xy[0]), float(run.truth.yaw[0])), cfg)
    events = sorted([(int(t), 0, k) for k, t in enumerate(run.dvl[:, 0])]
                    + [(int(t), 1, k) for k, t in enumerate(run.imu[:, 0])])
    wanted = sorted(int(t) for t in stamps)  # any before the first sample: the start's
    out: dict[int, float] = {}
    w = 0
    for stamp, kind, k in events:
        while w < len(wanted) and wanted[w] < stamp:
            out[wanted[w]] = float(dr.pose[2])
            w += 1
        if kind == 0:
            dr.on_dvl(stamp, float(run.dvl[k, 1]), float(run.dvl[k, 2]))
        else:
            dr.on_imu(float(run.imu[k, 1]), float(run.imu[k, 2]))
    for t in wanted[w:]:
        out[t] = float(dr.pose[2])
    return out


@dataclass(frozen=True)
class LoopRow:
    old_key: int
    new_key: int
    dims: int  # translation directions the loop measures (1: a straight wall's match)
    error_m: float  # along those directions
    error_z: float  # the same in the factor's sigmas (norm over the directions)
    heading_error_deg: float
    heading_z: float
    prior_heading_error_deg: float  # dead reckoning's relative heading against the truth
    floor_error_m: float  # the match on true poses from the loop's answer: along its directions
    floor_heading_error_deg: float
    range_m: float  # from the new keyframe to its matched points' centroid


@dataclass(frozen=True)
class PriorViews:
    """A mission's keyframes against the prior's (module docstring)."""

    keyframes: int
    near: int  # within radius_m of a prior keyframe, in any heading
    in_heading: int  # ... of one within max_heading_deg of its own heading
    radius_m: float
    max_heading_deg: float


def prior_views(poses: np.ndarray, first_own: int, radius_m: float, max_heading_deg: float
                ) -> PriorViews:
    """`PriorViews` of the keyframes from `first_own` on, against those before it; `poses`
    (N, 3): x, y, yaw of every keyframe, prior's first."""
    prior, own = poses[:first_own], poses[first_own:]
    near = np.zeros(len(own), bool)
    in_heading = np.zeros(len(own), bool)
    if len(prior) and len(own):
        d = np.hypot(own[:, None, 0] - prior[None, :, 0], own[:, None, 1] - prior[None, :, 1])
        turn = np.abs(wrap_angles(own[:, None, 2] - prior[None, :, 2]))
        close = d <= radius_m
        near = close.any(axis=1)
        in_heading = (close & (turn <= math.radians(max_heading_deg))).any(axis=1)
    return PriorViews(len(own), int(near.sum()), int(in_heading.sum()), radius_m,
                      max_heading_deg)


@dataclass(frozen=True)
class LoopAudit:
    rows: list[LoopRow]
    # a mission's recording: loops of the prior itself (audit them on the exploration), and
    # loops to prior keyframes left out because the prior's truth was not to be had
    prior_loops: int = 0
    unaudited: int = 0
    prior: str | None = None
    views: PriorViews | None = None  # a mission's: where it could have closed loops to the prior

    def summary(self) -> dict[str, float | int]:
        if not self.rows:
            return {"loops": 0}
        err = np.array([r.error_m for r in self.rows])
        floor = np.array([r.floor_error_m for r in self.rows])
        th = np.array([r.heading_error_deg for r in self.rows])
        floor_th = np.array([r.floor_heading_error_deg for r in self.rows])
        z = np.array([r.error_z for r in self.rows])
        return {
            "loops": len(self.rows), "one_direction": sum(r.dims == 1 for r in self.rows),
            "over_1m": int((err > 1.0).sum()), "error_median_m": float(np.median(err)),
            "error_p90_m": float(np.percentile(err, 90)), "error_max_m": float(err.max()),
            "error_z_rms": float(np.sqrt(np.mean(z**2))),
            "heading_rms_deg": float(np.sqrt(np.mean(th**2))),
            "heading_z_rms": float(np.sqrt(np.mean([r.heading_z**2 for r in self.rows]))),
            "floor_over_1m": int((floor > 1.0).sum()),
            "floor_median_m": float(np.median(floor)),
            "floor_p90_m": float(np.percentile(floor, 90)), "floor_max_m": float(floor.max()),
            "floor_heading_rms_deg": float(np.sqrt(np.mean(floor_th**2))),
            "range_median_m": float(np.median([r.range_m for r in self.rows]))}

    def to_json(self) -> dict:
        return {"summary": analysis._json_figures(self.summary()),
                "prior": self.prior, "prior_loops": self.prior_loops,
                "unaudited": self.unaudited,
                "prior_views": asdict(self.views) if self.views is not None else None,
                "loops": [analysis._json_figures(asdict(r)) for r in self.rows]}


def audit(path: Path, allow_truncated: bool = False) -> LoopAudit:
    """The loop audit of recording `path` (module docstring), with the loop parameters of the
    config recorded in it."""
    import gtsam

    from vmnav.services.slam import registration

    cfg = analysis.recorded_config(path)
    if cfg is None:
        raise RecordingError(f"{path} carries no vmnav.config metadata: it was not written by "
                             "vmnav's recorder")
    slam = cfg.slam
    graph = None
    scans: dict[int, np.ndarray] = {}

    def also(env: Envelope) -> None:  # what the audit needs besides the run's tracks
        nonlocal graph
        if env.topic in graph_feed.TOPICS:
            graph = graph_feed.follow(graph, env)
        elif env.topic == topics.SLAM_SCAN:
            msg = env.decode()
            scans[msg.key] = np.asarray(msg.points_xy, dtype=float)

    run = analysis.load_run(path, allow_truncated, also)
    if graph is None:
        raise RecordingError(f"{path} has no slam/graph: not a SLAM run (record an "
                             "exploration or a mission)")
    if not len(run.truth.stamps_ns):  # nor its source's (`analysis.load_run`)
        raise RecordingError(analysis.no_truth_reason(path) + ": no truth to audit loops against")
    stamps = dict(zip(graph.keys, graph.stamps_ns, strict=True))
    # this run's keyframes start at the last one no odometry factor leads into (a mission's
    # first is tied to the launch pose; the prior's come before it, on the exploration's clock)
    joined = {f.keys[1] for f in graph.factors if f.kind == "odometry"}
    first_own = max((k for k in graph.keys if k not in joined), default=0)

    def truth_of(keys: list[int], of: analysis.RunData) -> dict[int, np.ndarray]:
        poses = analysis.truth_pose_at(of, np.array([stamps[k] for k in keys], dtype=np.int64))
        return dict(zip(keys, poses, strict=True))

    truth = truth_of([k for k in graph.keys if k >= first_own], run)
    prior = _prior_recording(cfg) if first_own > 0 else None
    if prior is not None:
        truth.update(truth_of([k for k in graph.keys if k < first_own], prior[0]))
        scans = {**prior[1], **scans}
    dr_yaw = dead_reckoned_headings(run, cfg, np.array(
        [t for k, t in stamps.items() if k >= first_own]))
    graph_yaw = dict(zip(graph.keys, (p[2] for p in graph.poses), strict=True))

    def heading_error(key: int) -> float:
        # SLAM's heading for a keyframe: dead reckoning's, or a prior keyframe's smoothed one
        yaw = dr_yaw[stamps[key]] if key >= first_own else graph_yaw[key]
        return math.remainder(yaw - truth[key][2], math.tau)

    def submap(keys: range, frame: int) -> np.ndarray:
        # keyframe k's points in `frame`'s frame, laid out on the true poses
        parts = [registration.transform(scans[k], tuple(analysis.relative_pose(truth[frame],
                                                                            truth[k])))
                 for k in keys if k in scans and len(scans[k])]
        return np.vstack(parts) if parts else np.zeros((0, 2))

    rows = []
    prior_loops = unaudited = 0
    for f in graph.factors:
        if f.kind != "loop":
            continue
        j, i = f.keys
        if i < first_own:
            prior_loops += 1
            continue
        if j not in truth:
            unaudited += 1
            continue
        err, fixed, sig = analysis.loop_residual(f, truth[j], truth[i])
        true = gtsam.Pose2(*analysis.relative_pose(truth[j], truth[i]))
        cov = np.reshape(f.covariance, (3, 3))
        along = fixed.T @ err[:2]
        src = submap(range(i - slam.loop_source_keyframes, i + 1), i)
        tgt = submap(range(j - slam.loop_submap_keyframes, j + slam.loop_submap_keyframes + 1), j)
        floor_m = floor_deg = rng = float("nan")
        if len(src) >= 3 and len(tgt) >= 3:
            normals = registration.line_normals(tgt, slam.normal_neighbors)
            guess = tuple(float(v) for v in f.measurement)
            m = registration.icp(src, tgt, guess, slam.icp_max_distance_m, normals=normals)
            m = registration.icp(src, tgt, m.pose, slam.loop_refine_distance_m, normals=normals)
            e2 = gtsam.Pose2.Logmap(true.between(gtsam.Pose2(*m.pose)))
            floor_m, floor_deg = float(np.linalg.norm(fixed.T @ e2[:2])), math.degrees(e2[2])
            rng = float(np.linalg.norm(src.mean(axis=0)))
        rows.append(LoopRow(
            old_key=int(j), new_key=int(i), dims=int(fixed.shape[1]),
            error_m=float(np.linalg.norm(along)), error_z=float(np.linalg.norm(along / sig)),
            heading_error_deg=math.degrees(err[2]),
            heading_z=float(err[2] / math.sqrt(cov[2, 2])),
            prior_heading_error_deg=math.degrees(math.remainder(
                heading_error(i) - heading_error(j), math.tau)),
            floor_error_m=floor_m, floor_heading_error_deg=floor_deg, range_m=rng))
    views = prior_views(np.array(graph.poses, dtype=float).reshape(-1, 3), first_own,
                        slam.loop_search_radius_m, slam.loop_max_heading_deg
                        ) if first_own > 0 else None
    return LoopAudit(rows, prior_loops, unaudited,
                     cfg.mission.prior if first_own > 0 else None, views)


def _prior_recording(cfg: VmnavConfig) -> tuple[analysis.RunData, dict[int, np.ndarray]] | None:
    """A mission's prior exploration, when its recording is at hand and holds the truth: its run
    and keyframe scans. None otherwise (a slim prior, as `vmnav experiment` keeps, has none)."""
    path = Path(cfg.mission.prior) if cfg.mission.prior else None
    if path is None or not path.is_file():
        return None
    run = analysis.load_run(path, allow_truncated=True)
    if not len(run.truth.stamps_ns):
        return None
    try:  # the mission read this prior, so this is its compact copy, read in well under a second
        scans = load_prior(path).scans
    except RecordingError:
        return None
    return run, {k: np.asarray(s.points_xy, dtype=float) for k, s in scans.items()}


@dataclass(frozen=True)
class Verification:
    new_key: int
    old_key: int
    outcome: str  # "verified", or the test it failed (services/slam/loops.py, LoopCloser)
    x_m: float  # where the vehicle truly was at the new keyframe
    y_m: float


def verifications(path: Path, on_tick: Callable[[int, int], None] | None = None
                  ) -> list[Verification]:
    """How SLAM's verification of every loop candidate of recording `path` ended: SLAM re-run
    on its recorded inputs with its recorded config (`on_tick(k, ticks)` after each tick)."""
    from vmnav.services.slam.loops import LoopCloser
    from vmnav.shared.offline import Rerun, rerun_config
    from vmnav.shared.wiring import RunContext

    cfg = rerun_config(path)
    rerun = Rerun(path, "slam", RunContext("loops-why", cfg, ("slam",)))
    closer = getattr(rerun.service, "loops", None)
    if not isinstance(closer, LoopCloser):
        raise RecordingError(f"{path}: its slam service has no LoopCloser to ask")
    for _ in rerun.outputs(on_tick):
        pass
    run = analysis.load_run(path)
    stamps = np.array([kf.stamp_ns for kf in rerun.service.keyframes])  # type: ignore[attr-defined]
    truth = analysis.truth_pose_at(run, stamps) if len(stamps) else np.zeros((0, 3))
    # a candidate still queued was proposed at the last keyframe: the run ended before its turn
    return [Verification(k, j, "run ended" if outcome == "queued" else outcome,
                         float(truth[k][0]), float(truth[k][1]))
            for k, j, outcome in closer.outcomes]


def stretches(rows: list[Verification], keyframes_per_stretch: int = 50
              ) -> list[tuple[int, int, float, float, Counter[str]]]:
    """The outcomes counted per stretch of `keyframes_per_stretch` new keyframes, in route order:
    (first key, last key, mean true x, mean true y of its candidates, counts)."""
    groups: dict[int, list[Verification]] = {}
    for r in rows:
        groups.setdefault(r.new_key // keyframes_per_stretch, []).append(r)
    return [(g * keyframes_per_stretch, (g + 1) * keyframes_per_stretch - 1,
             float(np.mean([r.x_m for r in rs])), float(np.mean([r.y_m for r in rs])),
             Counter(r.outcome for r in rs))
            for g, rs in sorted(groups.items())]
