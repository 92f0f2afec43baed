"""Loop audit: every accepted loop of a SLAM recording against the recorded truth (`vmnav loops`).

For each loop factor of the final graph:

* its error along the directions it measures (a straight wall's match measures the offset
  across it, not along it: `analysis.loop_error_m`), in metres and in its own sigmas (z);
* its heading error, in degrees and in its own sigma;
* dead reckoning's relative heading between the two keyframes against the truth: the prior the
  loop ICP starts from and is pulled toward (`services/slam/loops.py`). It comes from replaying
  the recorded DVL and IMU through SLAM's own filter (`services/slam/ekf.py`, with the recorded
  config, from the true start pose as SLAM's starts); a keyframe older than the recording (a
  prior's, in a mission) takes its graph heading, as SLAM does;
* the sonar's share: the same match made again with both submaps laid out on the TRUE poses, ICP
  (no heading prior) started from the loop's own measurement. Where it comes back to the truth,
  the points fix what the loop got wrong, and the error was the estimate's (the heading prior,
  the submaps laid out on estimated poses); where it stays near the loop's answer, the points
  themselves leave it free (a match of structure seen from far off fixes its heading weakly,
  and a heading error turns into an offset at that range).

It reads only the recording (truth, DVL, IMU, slam/scan, the last slam/graph) and the config
recorded in it.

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

import numpy as np

from vmnav.shared import analysis, graph_feed, topics
from vmnav.shared.config import VmnavConfig
from vmnav.shared.errors import RecordingError
from vmnav.shared.recording import iter_envelopes


def dead_reckoned_headings(run: analysis.RunData, cfg: VmnavConfig,
                            stamps: np.ndarray) -> dict[int, float]:
    """SLAM's dead-reckoned heading at each of `stamps` inside the recording: its filter, built
    as `services/slam/service.py` builds it, fed the recorded DVL and IMU in the order SLAM's
    inbox gives them (stamp, then topic: a DVL sample first on a tie), read after the last
    sample at or before each stamp (a keyframe's sonar image comes after both on a tie)."""
    from vmnav.services.slam.ekf import DeadReckoning

    if not len(run.truth.stamps_ns) or not len(run.dvl):
        return {}
    imu, sensors = cfg.sim.imu, cfg.sim
    bias = (imu.heading_bias_sigma_rad, imu.heading_bias_tau_s) if cfg.slam.dead_reckoning_bias \
        else (0.0, math.inf)
    start = (*map(float, run.truth.xy[0]), float(run.truth.yaw[0]))
    dr = DeadReckoning(start, cfg.slam.prior_sigmas, sensors.dvl.sigma_mps, imu.sigma_yaw_rad,
                       imu.sigma_yaw_rate_radps, *bias)
    events = sorted([(int(t), 0, k) for k, t in enumerate(run.dvl[:, 0])]
                    + [(int(t), 1, k) for k, t in enumerate(run.imu[:, 0])])
    wanted = sorted(int(t) for t in stamps if t >= events[0][0])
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
class LoopAudit:
    rows: list[LoopRow]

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
    for env in iter_envelopes(path, allow_truncated):
        if env.topic in graph_feed.TOPICS:
            graph = graph_feed.follow(graph, env)
        elif env.topic == topics.SLAM_SCAN:
            msg = env.decode()
            scans[msg.key] = np.asarray(msg.points_xy, dtype=float)
    if graph is None:
        raise RecordingError(f"{path} has no slam/graph: not a SLAM run (record an "
                             "exploration or a mission)")
    run = analysis.load_run(path, allow_truncated)
    truth_kf = analysis.truth_pose_at(run, np.array(graph.stamps_ns))
    truth = {k: truth_kf[n] for n, k in enumerate(graph.keys)}
    stamps = dict(zip(graph.keys, graph.stamps_ns, strict=True))

    dr_yaw = dead_reckoned_headings(run, cfg, np.array(graph.stamps_ns))
    graph_yaw = dict(zip(graph.keys, (p[2] for p in graph.poses), strict=True))

    def heading_error(key: int) -> float:
        # SLAM's heading for a keyframe: dead reckoning's, or a prior keyframe's smoothed one
        yaw = dr_yaw.get(stamps[key], graph_yaw[key])
        return math.remainder(yaw - truth[key][2], math.tau)

    def submap(keys: range, frame: int) -> np.ndarray:
        # keyframe k's points in `frame`'s frame, laid out on the true poses
        parts = [registration.transform(scans[k], tuple(analysis.relative_pose(truth[frame],
                                                                            truth[k])))
                 for k in keys if k in scans and len(scans[k])]
        return np.vstack(parts) if parts else np.zeros((0, 2))

    rows = []
    for f in graph.factors:
        if f.kind != "loop":
            continue
        j, i = f.keys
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
    return LoopAudit(rows)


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
