"""Offline evaluation of recordings: what a run did, measured against the truth it recorded.

Nothing here runs inside a service: these are the numbers summaries, plots and reports show.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError
from shapely.geometry import LineString, Point

from vmnav.shared import topics
from vmnav.shared.config import VmnavConfig, config_from_json
from vmnav.shared.errors import RecordingError
from vmnav.shared.geometry import arc_lengths, polyline_length
from vmnav.shared.recording import iter_envelopes, read_metadata
from vmnav.shared.world import WORLD_RECORD, recorded_world

if TYPE_CHECKING:
    from vmnav.shared.bus import Envelope


@dataclass
class Track:
    stamps_ns: np.ndarray
    xy: np.ndarray  # (N, 2)
    yaw: np.ndarray

    @property
    def length_m(self) -> float:
        return polyline_length(self.xy)


@dataclass
class RunData:
    config: VmnavConfig | None
    truth: Track
    estimate: Track | None
    dvl: np.ndarray  # (N, 3): stamp_ns, u, v
    imu: np.ndarray  # (N, 3): stamp_ns, yaw, yaw_rate
    sonar_poses: np.ndarray  # (N, 3): truth x, y, yaw at each sonar image
    collided: bool
    estimate_cov: np.ndarray | None = None  # (N, 3, 3) slam/pose covariance, map frame


def recorded_config(path: Path) -> VmnavConfig | None:
    """The config recorded in `path`, None when it holds none. A config this version of vmnav
    cannot read (one written by another version: a field it does not know, or lacks) is a
    RecordingError that names the field."""
    records = read_metadata(path)
    meta = records.get("vmnav.config")
    if not meta:
        return None
    try:
        cfg = config_from_json(meta["json"])
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise RecordingError(
            f"{path} was recorded with a config this vmnav cannot read ({where}: "
            f"{first['msg'].lower()}): it was written by another version of vmnav; read it "
            "with that version") from None
    # the world it was made on, wherever its file is now (`world.recorded_world`)
    world = recorded_world(cfg.mission.world, records.get(WORLD_RECORD))
    return cfg if world == cfg.mission.world else cfg.with_overrides(mission={"world": world})


def source_recording(path: Path) -> tuple[str | None, Path | None]:
    """(the source recording a derived one names, `vmnav rerun`'s for instance; where it is:
    at that path (absolute since derived files record it so; older ones relative to where
    the command ran) or beside `path`, None when neither)."""
    named = read_metadata(path).get("vmnav.source", {}).get("file") or None
    if named is None:
        return None, None
    found = next((p for p in (Path(named), path.parent / Path(named).name) if p.is_file()),
                 None)
    return named, found


def no_truth_reason(path: Path) -> str:
    """Why `path` reads without a truth, for an error message: it names no source, or the one
    it names is not at hand."""
    named, _ = source_recording(path)
    if named is None:
        return f"{path} holds no sim/truth, and names no source recording that does"
    return (f"{path} holds no sim/truth; its source {named}, which does, is not at hand (run "
            "the command where that path leads, or put the source beside this file)")


def load_run(path: Path, allow_truncated: bool = False,
             also: Callable[[Envelope], None] | None = None) -> RunData:
    """The run's tracks and sensors; `also` sees every envelope on the way (a caller that needs
    other topics reads the recording once, not twice). A derived recording that holds no
    truth (`vmnav rerun FILE slam` records SLAM's topics only) takes the truth and the sensors
    from its source when that is at hand (`source_recording`): what the re-run was fed. Its
    own estimate and config stay its own."""
    run = _read_run(path, allow_truncated, also)
    if not len(run.truth.stamps_ns):
        _, found = source_recording(path)
        if found is not None:
            src = _read_run(found, allow_truncated, None)
            run = RunData(run.config, src.truth, run.estimate, src.dvl, src.imu,
                          src.sonar_poses, src.collided, run.estimate_cov)
    return run


def _read_run(path: Path, allow_truncated: bool,
              also: Callable[[Envelope], None] | None) -> RunData:
    truth, est, est_cov, dvl, imu, sonar_t = [], [], [], [], [], []
    collided = False
    for env in iter_envelopes(path, allow_truncated):
        if also is not None:
            also(env)
        if env.topic == topics.SIM_TRUTH:
            tr = env.decode()
            truth.append((env.stamp_ns, tr.x_m, tr.y_m, tr.yaw_rad))
            collided |= tr.collided
        elif env.topic == topics.SLAM_POSE:
            m = json.loads(env.payload)
            est.append((env.stamp_ns, m["x_m"], m["y_m"], m["yaw_rad"]))
            est_cov.append(m["covariance"])
        elif env.topic == topics.DVL:
            d = env.decode()
            dvl.append((env.stamp_ns, d.u_mps, d.v_mps))
        elif env.topic == topics.IMU:
            i = env.decode()
            imu.append((env.stamp_ns, i.yaw_rad, i.yaw_rate_radps))
        elif env.topic == topics.SONAR:
            sonar_t.append(env.stamp_ns)

    def track(rows: list) -> Track:
        a = np.array(rows, dtype=float).reshape(-1, 4)
        return Track(a[:, 0].astype(np.int64), a[:, 1:3], a[:, 3])

    t = track(truth)
    poses = np.zeros((0, 3))
    if len(t.stamps_ns) and sonar_t:
        idx = np.clip(np.searchsorted(t.stamps_ns, sonar_t), 0, len(t.stamps_ns) - 1)
        poses = np.column_stack([t.xy[idx], t.yaw[idx]])
    return RunData(recorded_config(path), t, track(est) if est else None,
                   np.array(dvl, dtype=float).reshape(-1, 3),
                   np.array(imu, dtype=float).reshape(-1, 3), poses, collided,
                   np.array(est_cov, dtype=float).reshape(-1, 3, 3) if est else None)


def dead_reckoning(dvl: np.ndarray, imu: np.ndarray, start_xy: np.ndarray) -> np.ndarray:
    """Position from DVL velocities rotated by the latest IMU heading (simple integration; the
    SLAM service's EKF does this properly). Returns (N, 2) at the DVL stamps."""
    idx = np.clip(np.searchsorted(imu[:, 0], dvl[:, 0], side="right") - 1, 0, len(imu) - 1)
    yaw = imu[idx, 1]
    dt = np.diff(dvl[:, 0], prepend=dvl[0, 0]) / 1e9
    vx = np.cos(yaw) * dvl[:, 1] - np.sin(yaw) * dvl[:, 2]
    vy = np.sin(yaw) * dvl[:, 1] + np.cos(yaw) * dvl[:, 2]
    return start_xy + np.column_stack([np.cumsum(vx * dt), np.cumsum(vy * dt)])


def cross_track_errors(xy: np.ndarray, route: np.ndarray) -> np.ndarray:
    """Distance of each position from the route polyline."""
    line = LineString(route)
    return np.array([line.distance(Point(p)) for p in xy])


def dead_reckoning_error(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    """(distance travelled, dead-reckoning position error) at every DVL sample, in metres."""
    dr = _dead_reckoned(run)
    if dr is None:
        return np.zeros(0), np.zeros(0)
    xy, idx = dr
    along = arc_lengths(run.truth.xy)
    return along[idx], np.hypot(*(xy - run.truth.xy[idx]).T)


def _dead_reckoned(run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    """Dead reckoning at every DVL sample and the truth sample of each (None: too short)."""
    if len(run.dvl) < 2 or len(run.imu) < 1 or len(run.truth.xy) < 2:
        return None
    dr = dead_reckoning(run.dvl, run.imu, run.truth.xy[0])
    idx = np.clip(np.searchsorted(run.truth.stamps_ns, run.dvl[:, 0]), 0, len(run.truth.xy) - 1)
    return dr, idx


def error_at_distance(distance: np.ndarray, error: np.ndarray, at_m: float) -> float:
    """The error once `at_m` metres have been travelled (nan if the run is shorter)."""
    k = int(np.searchsorted(distance, at_m))
    return float(error[k]) if k < len(error) else float("nan")


@dataclass
class SlamReport:
    distance_m: float
    keyframes: int
    icp_factors: int
    loops_accepted: int
    loops_rejected: int
    slam_rmse_m: float  # the online estimate (slam/pose), what guidance steered on
    graph_rmse_m: float  # the final, smoothed keyframe poses: what a mission loads as its prior
    dead_reckoning_rmse_m: float
    worst_loop_error_m: float  # accepted loop measurement against the truth (along what it fixes)
    mean_nees: float  # final graph's keyframe positions, 2-DOF (expected value 2)
    online_nees: float  # slam/pose positions against the truth, 2-DOF (expected value 2)
    # the first keyframe's heading against the truth: nothing in the paper's model (prior,
    # odometry, ICP, loops) observes it after the start, so it turns the whole map about the
    # start; anchor_floor_m is the graph RMSE that this turn alone gives with every relative
    # pose right: the part of graph_rmse_m that no loop closure can remove
    anchor_heading_error_deg: float
    anchor_floor_m: float
    # the final graph's RMSE after the rigid motion (rotation and translation) that best fits
    # it to the truth: the absolute trajectory error (ATE), what the relative poses got wrong
    graph_ate_m: float
    dead_reckoning_ate_m: float  # the same for dead reckoning, at every DVL sample

    def to_json(self) -> dict[str, float | None]:
        return _json_figures(self.__dict__)


def _json_figures(figures: dict[str, float]) -> dict[str, float | None]:
    """Figures for JSON: rounded, and null for one a short run could not measure (NaN is not
    JSON)."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else
                round(v, 4) if isinstance(v, float) else v) for k, v in figures.items()}


def truth_pose_at(run: RunData, stamps: np.ndarray) -> np.ndarray:
    """The true (x, y, yaw) at each stamp: the first truth sample at or after it."""
    idx = np.clip(np.searchsorted(run.truth.stamps_ns, stamps), 0, len(run.truth.xy) - 1)
    return np.column_stack([run.truth.xy[idx], run.truth.yaw[idx]])


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose of b in a's frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1],
                     (b[2] - a[2] + np.pi) % (2 * np.pi) - np.pi])


def slam_report(path: Path, allow_truncated: bool = False) -> SlamReport:
    """SLAM against the truth of its own recording (the quality figures of the SLAM issue)."""
    from vmnav.shared import graph_feed

    graph = None

    def follow(env: Envelope) -> None:
        nonlocal graph
        if env.topic in graph_feed.TOPICS:
            graph = graph_feed.follow(graph, env)

    run = load_run(path, allow_truncated, follow)  # one read for the tracks and the graph
    if graph is None or run.estimate is None:
        raise ValueError(f"{path} has no slam/graph: not a SLAM run")
    est = run.estimate
    truth_at_est = truth_pose_at(run, est.stamps_ns)
    slam_rmse = float(np.sqrt(np.mean(np.sum((est.xy - truth_at_est[:, :2]) ** 2, axis=1))))
    dr = _dead_reckoned(run)  # integrated once for both figures
    dr_rmse = dr_ate = float("nan")
    if dr is not None:
        dr_xy, dr_truth = dr[0], run.truth.xy[dr[1]]
        dr_rmse = float(np.sqrt(np.mean(np.sum((dr_xy - dr_truth) ** 2, axis=1))))
        dr_ate = aligned_rmse_m(dr_xy, dr_truth)
    stamps = np.array(graph.stamps_ns)
    truth_kf = truth_pose_at(run, stamps)
    key_index = {k: i for i, k in enumerate(graph.keys)}
    worst = 0.0
    for f in graph.factors:
        if f.kind == "loop":
            j, i = key_index[f.keys[0]], key_index[f.keys[1]]
            worst = max(worst, loop_error_m(f, truth_kf[j], truth_kf[i]))
    nees = []
    for pose, cov, truth in zip(graph.poses, graph.covariances, truth_kf, strict=True):
        c = np.reshape(cov, (3, 3))
        ct, st = np.cos(pose[2]), np.sin(pose[2])
        R = np.array([[ct, -st], [st, ct]])
        pos_cov = R @ c[:2, :2] @ R.T  # GTSAM's body frame to map
        e = np.array(pose[:2]) - truth[:2]
        nees.append(float(e @ np.linalg.solve(pos_cov, e)))
    online = []
    for xy, cov, truth in zip(est.xy, run.estimate_cov, truth_at_est, strict=True):
        e = xy - truth[:2]
        online.append(float(e @ np.linalg.solve(cov[:2, :2], e)))
    kinds = [f.kind for f in graph.factors]
    poses = np.array(graph.poses)
    kf_err = poses[:, :2] - truth_kf[:, :2]
    anchor = math.remainder(poses[0, 2] - truth_kf[0, 2], math.tau)
    return SlamReport(
        distance_m=run.truth.length_m, keyframes=len(graph.keys),
        icp_factors=kinds.count("icp"), loops_accepted=kinds.count("loop"),
        loops_rejected=graph.loops_rejected, slam_rmse_m=slam_rmse,
        graph_rmse_m=float(np.sqrt(np.mean(np.sum(kf_err**2, axis=1)))),
        dead_reckoning_rmse_m=dr_rmse, worst_loop_error_m=worst,
        mean_nees=float(np.mean(nees)) if nees else float("nan"),
        online_nees=float(np.mean(online)) if online else float("nan"),
        anchor_heading_error_deg=math.degrees(anchor),
        anchor_floor_m=rotation_floor_m(truth_kf[:, :2], anchor),
        graph_ate_m=aligned_rmse_m(poses[:, :2], truth_kf[:, :2]),
        dead_reckoning_ate_m=dr_ate)


def rotation_floor_m(truth_xy: np.ndarray, angle_rad: float) -> float:
    """RMSE of the trajectory `truth_xy` turned by `angle_rad` about its first point."""
    d = truth_xy - truth_xy[0]
    return float(abs(2.0 * math.sin(angle_rad / 2.0)) * np.sqrt(np.mean(np.sum(d**2, axis=1))))


def aligned_rmse_m(est_xy: np.ndarray, truth_xy: np.ndarray) -> float:
    """RMSE of `est_xy` after the rotation and translation that best fit it to `truth_xy`
    (least squares, the absolute trajectory error of SLAM benchmarks)."""
    a, b = est_xy - est_xy.mean(axis=0), truth_xy - truth_xy.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    rot = (u @ np.diag([1.0, d]) @ vt).T  # maps a onto b
    return float(np.sqrt(np.mean(np.sum((a @ rot.T - b) ** 2, axis=1))))


def loop_residual(f: Any, truth_j: np.ndarray, truth_i: np.ndarray,
                  free_sigma_m: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A loop factor's measurement against the true relative pose: the error (x, y, theta in
    GTSAM's tangent space), the translation directions it measures (unit columns) and its sigma
    along each. A match of a straight wall fixes only the offset across it: its factor's sigma
    along the wall (> `free_sigma_m`) says it measures nothing there."""
    import gtsam

    true = gtsam.Pose2(*relative_pose(truth_j, truth_i))
    err = gtsam.Pose2.Logmap(true.between(gtsam.Pose2(*f.measurement)))
    vals, vecs = np.linalg.eigh(np.reshape(f.covariance, (3, 3))[:2, :2])
    measured = vals < free_sigma_m**2
    return err, vecs[:, measured], np.sqrt(vals[measured])


def loop_error_m(f: Any, truth_j: np.ndarray, truth_i: np.ndarray,
                 free_sigma_m: float = 10.0) -> float:
    """How far a loop factor's measurement lies from the true relative pose, along the
    directions it measures (`loop_residual`)."""
    err, fixed, _ = loop_residual(f, truth_j, truth_i, free_sigma_m)
    return float(np.linalg.norm(fixed.T @ err[:2]))


@dataclass
class MissionTrace:
    """A mission's estimate against its truth, sample by sample (slam/pose rate)."""

    stamps_ns: np.ndarray
    distance_m: np.ndarray  # travelled (truth) at each sample
    estimate: np.ndarray  # (N, 3) x, y, yaw
    covariance: np.ndarray  # (N, 3, 3), map frame
    truth: np.ndarray  # (N, 3)

    @property
    def uncertainty(self) -> np.ndarray:
        """det(Sigma_x)^(1/3) of the pose covariance: the paper's pose uncertainty metric."""
        return np.cbrt(np.maximum(np.linalg.det(self.covariance), 0.0))

    @property
    def error_m(self) -> np.ndarray:
        return np.hypot(*(self.estimate[:, :2] - self.truth[:, :2]).T)


def mission_trace(path: Path, allow_truncated: bool = False,
                  run: RunData | None = None) -> MissionTrace:
    """The estimate against the truth; `run`: the recording's `load_run`, when already read
    (its estimate is the recording's slam/pose, so nothing is read again)."""
    run = run or load_run(path, allow_truncated)
    if run.estimate is None:
        s, est, cov = np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
    else:
        s = run.estimate.stamps_ns
        est = np.column_stack([run.estimate.xy, run.estimate.yaw])
        cov = run.estimate_cov
    truth = truth_pose_at(run, s) if len(s) else np.zeros((0, 3))
    along = arc_lengths(run.truth.xy)
    idx = np.clip(np.searchsorted(run.truth.stamps_ns, s), 0, max(len(along) - 1, 0))
    return MissionTrace(s, along[idx] if len(along) else np.zeros(len(s)), est, cov, truth)


@dataclass
class MissionReport:
    distance_m: float
    uncertainty_mean: float  # det(Sigma_x)^(1/3), m^(2/3) rad^(1/3)
    uncertainty_max: float
    uncertainty_final: float
    rmse_m: float
    final_error_m: float
    replans: int
    revisits: int  # replans that chose a place-revisiting action
    utility_ms_mean: float  # wall time of one replan's utility evaluation (all candidates)
    astar_ms_mean: float
    loops_accepted: int

    def to_json(self) -> dict[str, float | None]:
        return _json_figures(self.__dict__)


def mission_report(path: Path, allow_truncated: bool = False) -> MissionReport:
    """The mission's summary figures."""
    return read_mission(path, allow_truncated)[2]


def read_mission(path: Path, allow_truncated: bool = False
                 ) -> tuple[RunData, MissionTrace, MissionReport]:
    """A mission recording's tracks (`load_run`), its estimate against the truth and its
    summary figures, from one read of the file."""
    from vmnav.shared import graph_feed

    replans = revisits = 0
    timing: dict[str, list[float]] = {"utility": [], "astar": []}
    graph, first_key = None, None

    def follow(env: Envelope) -> None:
        nonlocal replans, revisits, graph, first_key
        if env.topic == topics.PATH:
            m = json.loads(env.payload)
            if m["kind"] != "none":
                replans += 1
                revisits += m["kind"] == "pr"
        elif env.topic == topics.timing("planner"):
            m = json.loads(env.payload)
            if m["name"] in timing:
                timing[m["name"]].append(m["wall_s"] * 1e3)
        elif env.topic in graph_feed.TOPICS:
            graph = graph_feed.follow(graph, env)
            if first_key is None and graph is not None:
                first_key = graph.keys[-1]  # the first graph ends with the mission's first keyframe

    run = load_run(path, allow_truncated, follow)
    trace = mission_trace(path, allow_truncated, run)
    # loops this mission closed: to keyframes of its own or of the prior
    loops = 0 if graph is None else sum(f.kind == "loop" and max(f.keys) > first_key
                                        for f in graph.factors)
    u, e = trace.uncertainty, trace.error_m
    nan = float("nan")
    report = MissionReport(
        distance_m=run.truth.length_m,
        uncertainty_mean=float(u.mean()) if len(u) else nan,
        uncertainty_max=float(u.max()) if len(u) else nan,
        uncertainty_final=float(u[-1]) if len(u) else nan,
        rmse_m=float(np.sqrt(np.mean(e**2))) if len(e) else nan,
        final_error_m=float(e[-1]) if len(e) else nan,
        replans=replans, revisits=revisits,
        utility_ms_mean=float(np.mean(timing["utility"])) if timing["utility"] else nan,
        astar_ms_mean=float(np.mean(timing["astar"])) if timing["astar"] else nan,
        loops_accepted=loops)
    return run, trace, report


def well_localised(logdet: np.ndarray, prior_sigma_m: float) -> tuple[int, float]:
    """(cells the virtual map observed, the share of them with log det Sigma_v <= 0), of a
    map's log det grid: log det <= 0 is a position uncertainty of about 1 m or better (det
    Sigma_v <= 1 m^4). A cell never observed keeps the prior's log det, 4 log prior_sigma_m.
    The share is NaN when no cell was observed."""
    logdet = np.asarray(logdet, dtype=float)
    observed = logdet < 4.0 * np.log(prior_sigma_m) - 1e-9
    n = int(observed.sum())
    return n, float((logdet[observed] <= 0.0).mean()) if n else float("nan")


@dataclass
class BuiltVirtualMap:
    """A virtual map built offline from the last graph and occupancy grid of a recording (their
    patches applied)."""

    vm: Any  # messages.VirtualMap
    graph: Any  # messages.PoseGraph it was built from
    config: VmnavConfig  # the recording's (else the defaults): the mapper's parameters
    stamp_ns: int  # the later of the two inputs' stamps: the map's stamp
    wall_s: float  # the build's wall-clock seconds

    def well_localised(self) -> tuple[int, float]:
        """(cells the map has observed, the share of them with log det Sigma_v <= 0):
        `well_localised` with the recording's prior Sigma_0."""
        return well_localised(self.vm.logdet, self.config.mapper.prior_sigma_m)

    def write(self, out: Path, metadata: dict[str, dict[str, str]]) -> None:
        """A recording holding the map alone, on map/virtual as the mapper publishes it."""
        from vmnav.shared.bus import Envelope
        from vmnav.shared.recording import RecordingWriter

        writer = RecordingWriter(out, metadata)
        try:
            writer.write(Envelope(topics.VIRTUAL_MAP, self.stamp_ns, self.vm.encode(), "mapper", 0))
        finally:
            writer.close()


def build_virtual_map(path: Path) -> BuiltVirtualMap:
    """The virtual map of the last graph and occupancy grid (patches applied) of the recording
    at `path`, with the mapper parameters of its config (`vmnav vmap`)."""
    import time

    from vmnav.services.mapper.builder import build
    from vmnav.services.mapper.service import params_of
    from vmnav.shared.config import load_config
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.prior import read_exploration

    found = read_exploration(path, scans=False)
    if missing := found.missing():
        raise RecordingError(f"{path} has no {' or '.join(missing)}: record an exploration "
                             "first (vmnav explore ENV)")
    assert found.graph is not None and found.occupancy is not None
    cfg = recorded_config(path) or load_config()
    graph, occupancy = found.graph.decode(), found.occupancy
    stamp = max(found.graph.stamp_ns, occupancy.stamp_ns)
    t0 = time.perf_counter()
    vm = build(graph, occupancy, params_of(cfg), stamp)
    return BuiltVirtualMap(vm, graph, cfg, stamp, time.perf_counter() - t0)
