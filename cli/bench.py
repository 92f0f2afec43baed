"""`vmnav bench bus`: lockstep tick rate under both runners and Zenoh publish -> receive throughput.

Figures are medians over repeated runs; wall time is measured here only, never asserted in tests.
"""

from __future__ import annotations

import os
import queue
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console
from rich.table import Table

from vmnav.shared.config import load_config
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph


def lockstep_ticks_per_s(runner: str, ticks: int, workdir: Path) -> tuple[float, float]:
    """Ticks per wall second of the 6-service bench graph, start-up excluded, and the CPU time
    all its processes spend per tick (user + system, between 10 % and 80 % of the run): on a
    shared machine the second figure varies less than the first."""
    import psutil

    cfg = load_config(
        run={"max_sim_time_s": ticks / 10.0, "tick_hz": 10.0},
        toy={"target_xy_m": (1e6, 0.0)},  # never reached: the run lasts all its ticks
    )
    stamps: list[float] = []
    cpu: list[float] = []
    window = (max(1, ticks // 10), max(2, ticks * 8 // 10))

    def on_tick(t_ns: int, status: Any) -> None:
        stamps.append(time.perf_counter())
        if len(stamps) in window:
            me = psutil.Process()
            times = [p.cpu_times() for p in (me, *me.children(recursive=True))]
            cpu.append(sum(t.user + t.system for t in times))

    launch("bench", graph("bench"), cfg, runner, workdir / f"bench-{runner}.mcap", on_tick)
    cpu_ms = 1e3 * (cpu[1] - cpu[0]) / (window[1] - window[0]) if len(cpu) == 2 else float("nan")
    return (len(stamps) - 1) / (stamps[-1] - stamps[0]), cpu_ms


def throughput(size_bytes: int, messages: int) -> dict[str, float]:
    """Messages/s and MB/s from a publisher process to this process through a loopback router,
    from the first publish to the last receive (CLOCK_MONOTONIC is shared by all processes)."""
    from vmnav.shared.zenoh_runner import free_port, open_session, session_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(session_config("router", [endpoint]))
    got: queue.SimpleQueue[tuple[int, int]] = queue.SimpleQueue()

    def on_sample(s: Any) -> None:
        got.put((time.monotonic_ns(), int.from_bytes(s.payload.to_bytes()[:8], "little")))

    sub = session.declare_subscriber("vmnav/bench/throughput", on_sample)
    pub = subprocess.Popen([sys.executable, "-m", "vmnav.cli.bench", endpoint, str(size_bytes),
                            str(messages)])
    try:
        samples = [got.get(timeout=60) for _ in range(messages)]
    finally:
        pub.wait(timeout=60)
        sub.undeclare()
        session.close()
    first_sent = samples[0][1]
    last_received = samples[-1][0]
    rate = messages / ((last_received - first_sent) / 1e9)
    latency_ms = statistics.median((r - s) / 1e6 for r, s in samples)
    return {"msgs_per_s": rate, "mb_per_s": rate * size_bytes / 1e6, "latency_ms": latency_ms}


def _publisher(endpoint: str, size_bytes: int, messages: int) -> None:
    import zenoh

    from vmnav.shared.zenoh_runner import open_session, session_config

    session = open_session(session_config("peer", ["tcp/127.0.0.1:0"], [endpoint]))
    pub = session.declare_publisher("vmnav/bench/throughput",
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    while not pub.matching_status.matching:
        time.sleep(0.01)
    filler = bytes(max(0, size_bytes - 8))
    for _ in range(messages):
        pub.put(time.monotonic_ns().to_bytes(8, "little") + filler)
    time.sleep(0.5)  # let the last samples leave before the session closes
    session.close()


def bench_bus(ticks: int, repeats: int, messages: int, console: Console) -> dict[str, Any]:
    results: dict[str, Any] = {"repeats": repeats, "ticks": ticks, "services": 6}
    with tempfile.TemporaryDirectory() as tmp:
        for runner in ("inproc", "zenoh"):
            runs, cpus = [], []
            for i in range(repeats):
                rate, cpu_ms = lockstep_ticks_per_s(runner, ticks, Path(tmp))
                runs.append(rate)
                cpus.append(cpu_ms)
                console.print(f"lockstep {runner} run {i + 1}/{repeats}: {rate:.0f} ticks/s, "
                              f"{cpu_ms:.2f} ms CPU per tick")
            results[f"ticks_per_s_{runner}"] = statistics.median(runs)
            results[f"ticks_per_s_{runner}_runs"] = runs
            results[f"cpu_ms_per_tick_{runner}"] = statistics.median(cpus)
    for size in (1_000, 100_000):
        runs = [throughput(size, messages) for _ in range(repeats)]
        key = f"{size // 1000}kb"
        results[f"throughput_{key}_msgs_per_s"] = statistics.median(r["msgs_per_s"] for r in runs)
        results[f"throughput_{key}_mb_per_s"] = statistics.median(r["mb_per_s"] for r in runs)
        results[f"latency_{key}_ms"] = statistics.median(r["latency_ms"] for r in runs)
    table = Table("figure", "median", title=f"vmnav bench bus ({repeats} repeats)")
    table.add_row("lockstep ticks/s, 6 services, inproc", f"{results['ticks_per_s_inproc']:.0f}")
    table.add_row("lockstep ticks/s, 6 services, zenoh", f"{results['ticks_per_s_zenoh']:.0f}")
    for runner in ("inproc", "zenoh"):
        table.add_row(f"lockstep CPU ms per tick, all processes, {runner}",
                      f"{results[f'cpu_ms_per_tick_{runner}']:.2f}")
    for key in ("1kb", "100kb"):
        table.add_row(f"throughput {key}: msgs/s", f"{results[f'throughput_{key}_msgs_per_s']:.0f}")
        table.add_row(f"throughput {key}: MB/s", f"{results[f'throughput_{key}_mb_per_s']:.1f}")
        table.add_row(f"median latency {key}: ms", f"{results[f'latency_{key}_ms']:.2f}")
    console.print(table)
    return results


if __name__ == "__main__":  # the publisher process of `throughput`
    _publisher(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))


def bench_sim(world: str, sim_seconds: float, repeats: int, console: Console) -> dict[str, Any]:
    """The simulator core alone on one thread: real-time factor of full ticks (vehicle, DVL,
    IMU, sonar, message encoding), vehicle steps/s, sonar images/s."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    from vmnav.services.sim import vehicle
    from vmnav.services.sim.service import make
    from vmnav.shared import topics
    from vmnav.shared.bus import Envelope
    from vmnav.shared.messages import Thrust
    from vmnav.shared.wiring import RunContext

    cfg = load_config(mission={"world": world})
    ctx = RunContext("bench", cfg, ("sim",), None, {})
    thrust = Envelope.wrap(topics.THRUST, 0, Thrust(surge_n=700.0, sway_n=0.0, yaw_nm=60.0))
    factors, steps, images = [], [], []
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if cpus:  # one core for real: open3d's ray casting has thread pools of its own
        os.sched_setaffinity(0, {min(cpus)})
    with threadpool_limits(1):
        for i in range(repeats):
            sim = make("sim", ctx)
            sim.step(0, [thrust])
            ticks = round(sim_seconds * cfg.run.tick_hz)
            t0 = time.perf_counter()
            for k in range(1, ticks + 1):
                sim.step(k * cfg.run.tick_ns, [])
            factors.append(sim_seconds / (time.perf_counter() - t0))
            state, tau, n = np.array([50.0, 50.0, 0, 1.0, 0, 0.1]), np.array([700.0, 0, 60]), 5000
            t0 = time.perf_counter()
            for _ in range(n):
                state = vehicle.step(sim.m.params, state, tau, 0.02)
            steps.append(n / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            for j in range(200):
                sim.m.sonar.render(*sim.state[:2], j * 0.03)
            images.append(200 / (time.perf_counter() - t0))
            console.print(f"sim run {i + 1}/{repeats}: {factors[-1]:.0f}x real time")
    if cpus:
        os.sched_setaffinity(0, cpus)
    results = {
        "world": world, "repeats": repeats, "sim_seconds": sim_seconds,
        "real_time_factor": statistics.median(factors),
        "vehicle_steps_per_s": statistics.median(steps),
        "sonar_images_per_s": statistics.median(images),
    }
    table = Table("figure", "median", title=f"vmnav bench sim ({world}, {repeats} repeats)")
    table.add_row("real-time factor, full sim (one core)", f"{results['real_time_factor']:.0f}x")
    table.add_row("vehicle RK4 steps/s", f"{results['vehicle_steps_per_s']:.0f}")
    table.add_row("sonar images/s", f"{results['sonar_images_per_s']:.0f}")
    console.print(table)
    return results


def synthetic_prior(keyframes: int, width_m: float, height_m: float):  # type: ignore[no-untyped-def]
    """A lawnmower graph of `keyframes` keyframes with growing covariances over an open map
    with a few walls: the mapper's worst case of that size (every keyframe sees open water)."""
    import numpy as np

    from vmnav.shared.messages import OccupancyGrid, PoseGraph

    lanes = 8
    per_lane = keyframes // lanes
    poses, covs = [], []
    for lane in range(lanes):
        y = height_m * (lane + 0.5) / lanes
        xs = np.linspace(10, width_m - 10, per_lane)
        heading = 0.0 if lane % 2 == 0 else np.pi
        for x in xs if lane % 2 == 0 else xs[::-1]:
            k = len(poses)
            poses.append((float(x), float(y), heading))
            covs.append(tuple(np.reshape(np.diag([0.05, 0.05, 1e-4]) * (1 + k / 50), 9)))
    grid = np.zeros((int(height_m / 0.2), int(width_m / 0.2)), np.int8)
    grid[:, ::250] = 100  # a wall every 50 m
    graph = PoseGraph(keys=tuple(range(len(poses))), stamps_ns=tuple(range(len(poses))),
                      poses=tuple(poses), covariances=tuple(covs), factors=())
    return graph, OccupancyGrid(0, (0.0, 0.0), 0.2, grid)


def prior_of(world: str, console: Console) -> Path:
    """The world's seed-0 exploration, explored first when it is missing."""
    path = Path("recordings") / f"explore-{Path(world).stem}-0.mcap"
    if not path.exists():
        console.print(f"no prior for {world}: exploring it first ({path})")
        explore_cfg = load_config(mission={"world": world, "route": "explore"},
                                  control={"pose_source": "slam/pose"},
                                  run={"max_sim_time_s": 3600.0})
        launch("explore", graph("explore"), explore_cfg, "inproc", path)
    return path


def bench_mapper(worlds: list[str], repeats: int, console: Console) -> dict[str, Any]:
    """Virtual-map build time (median of `repeats`) for the worlds' exploration priors and for a
    synthetic 1000-keyframe prior over 300 x 200 m, on one core."""
    from threadpoolctl import threadpool_limits

    from vmnav.services.mapper.builder import build
    from vmnav.services.mapper.service import params_of
    from vmnav.shared.prior import load_prior

    cfg = load_config()
    params = params_of(cfg)
    priors = {}
    for world in worlds:
        prior = load_prior(prior_of(world, console))
        priors[world] = (prior.graph, prior.occupancy)
    priors["synthetic-1000"] = synthetic_prior(1000, 300.0, 200.0)
    results: dict[str, Any] = {"repeats": repeats}
    table = Table("prior", "keyframes", "cells", "median build s",
                  title=f"vmnav bench mapper ({repeats} repeats, one core)")
    with threadpool_limits(1):
        for name, (g, occ) in priors.items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                vm = build(g, occ, params, 0)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            results[name] = {"keyframes": len(g.keys), "cells": int(vm.cov_xx.size),
                             "build_s": med}
            table.add_row(name, str(len(g.keys)), str(vm.cov_xx.size), f"{med:.3f}")
    console.print(table)
    return results


def bench_slam(world: str, laps: int, console: Console,
               config: Path | None = None) -> dict[str, Any]:
    """Keyframe update time of the SLAM core alone, one core: the sensor stream of the world's
    exploration recording fed `laps` times (stamps shifted), every keyframe timed; `config`'s
    values replace the recording's."""
    import json

    import numpy as np
    from threadpoolctl import threadpool_limits

    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.bus import Envelope
    from vmnav.shared.recording import iter_envelopes
    from vmnav.shared.wiring import RunContext, build

    path = prior_of(world, console)
    cfg = recorded_config(path) or load_config(mission={"world": world})
    if config is not None:
        from vmnav.shared.config import with_file

        cfg = with_file(cfg, config)
    sensors = [e for e in iter_envelopes(path) if e.topic in (topics.DVL, topics.IMU,
                                                              topics.SONAR)]
    duration = sensors[-1].stamp_ns + cfg.run.tick_ns
    slam = build("slam", RunContext("bench", cfg, ("slam",), None, {}))
    times: list[float] = []  # per keyframe: its update
    map_times: list[float] = []
    # per keyframe: the work of the ticks after it, (timing name, wall s): its loop stages
    # ("loop") and its share of the marginals recomputed after a loop closure
    after: list[list[tuple[str, float]]] = []
    # per tick: (keyframes so far, wall s of the whole step): what the lockstep waits for
    ticks: list[tuple[int, float]] = []
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if cpus:
        os.sched_setaffinity(0, {min(cpus)})
    with threadpool_limits(1):
        for lap in range(laps):
            i, shift = 0, lap * duration
            stream = [Envelope(e.topic, e.stamp_ns + shift, e.payload, e.publisher, e.seq)
                      for e in sensors]
            for t in range(shift, shift + duration, cfg.run.tick_ns):
                batch = []
                while i < len(stream) and stream[i].stamp_ns <= t:
                    batch.append(stream[i])
                    i += 1
                wall0 = time.perf_counter()
                outs = slam.step(t, batch)
                ticks.append((len(times), time.perf_counter() - wall0))
                for out in outs:
                    if out.topic == topics.timing(slam.name):
                        m = json.loads(out.payload)
                        if m["name"] == "keyframe":
                            times.append(m["wall_s"])
                            after.append([])
                        elif m["name"] == "map":
                            map_times.append(m["wall_s"])
                        elif after:
                            after[-1].append((m["name"], m["wall_s"]))
            console.print(f"lap {lap + 1}/{laps}: {len(times)} keyframes")
    if cpus:
        os.sched_setaffinity(0, cpus)
    ms = np.array(times) * 1e3
    map_ms = np.array(map_times) * 1e3
    from collections import Counter

    results: dict[str, Any] = {"world": world, "laps": laps, "keyframes": len(ms),
                               # the final graph's factors by kind: what the config put in it
                               "factors": dict(Counter(f.kind for f in slam.backend.factors))}
    tick_kf = np.array([k for k, _ in ticks])
    tick_ms = np.array([w for _, w in ticks]) * 1e3
    table = Table("at", "upd med", "upd p99", "stage p99", "+st med", "+st p99", "map med",
                  "map p99", "tick p99", "tick max", box=box.SIMPLE_HEAD,
                  title=f"vmnav bench slam ({world}): ms, around N keyframes",
                  caption="upd: the keyframe update (registration + iSAM2 + marginals + PCM "
                  "of the loops verified since the last keyframe); stage: one stage of loop "
                  "verification (one per tick between keyframes); +st: a keyframe's update and "
                  "the work of the ticks "
                  "after it together (its loop stages; after a loop closure, its share of the "
                  "old marginals, the submaps it moved); "
                  "map: occupancy update and messages; tick: all of SLAM's work in one tick "
                  "(what the lockstep waits for), over the ticks between those keyframes")
    missing: list[str] = []
    for at in (100, 500, 1000):
        if len(ms) < at:
            missing.append(str(at))
            continue
        span = slice(max(0, at - 25), at + 25)
        window, mwin = ms[span], map_ms[span]
        stages = [1e3 * wall for work in after[span] for name, wall in work if name == "loop"]
        flat = np.array(stages) if stages else np.zeros(1)
        total = window + np.array([1e3 * sum(wall for _, wall in work) for work in after[span]])
        row = {"median_ms": float(np.median(window)), "p99_ms": float(np.percentile(window, 99)),
               "loop_stage_median_ms": float(np.median(flat)),
               "loop_stage_p99_ms": float(np.percentile(flat, 99)),
               "with_loop_median_ms": float(np.median(total)),
               "with_loop_p99_ms": float(np.percentile(total, 99)),
               "map_median_ms": float(np.median(mwin)),
               "map_p99_ms": float(np.percentile(mwin, 99))}
        in_span = tick_ms[(tick_kf >= span.start) & (tick_kf < span.stop)]
        row["tick_p99_ms"] = float(np.percentile(in_span, 99))
        row["tick_max_ms"] = float(in_span.max())
        results[f"at_{at}"] = row
        table.add_row(str(at), *("-" if k == "loop_stage_p99_ms" and not row[k]
                                 else f"{row[k]:.1f}" for k in (
            "median_ms", "p99_ms", "loop_stage_p99_ms", "with_loop_median_ms",
            "with_loop_p99_ms", "map_median_ms", "map_p99_ms", "tick_p99_ms",
            "tick_max_ms")))
    if table.row_count:
        console.print(table)
    if missing:
        console.print(f"{', '.join(missing)} keyframes: not reached ({len(ms)} keyframes; "
                      "more --laps)")
    return results


def bench_planner(worlds: list[str], positions: int, console: Console) -> dict[str, Any]:
    """Per replan, on one core: the wall time of the utility evaluation of all candidates (the
    paper's Table I measure) and of the replan's A* searches, for EM, VM (and vm-rel,
    vm-heading and vm-heading-rel, whose first replan also builds their maps, and the two
    that search, whose utility search is timed apart: its first replan costs every edge) and SD,
    replanning from `positions` points along each world's exploration route to each of its
    three goals, on the world's prior (its occupancy map and virtual map; for EM its graph,
    with the vehicle as a new keyframe tied by odometry to the prior keyframe nearest it)."""
    import numpy as np
    from rich import box
    from threadpoolctl import threadpool_limits

    from vmnav.services.mapper.builder import build
    from vmnav.services.mapper.service import params_of
    from vmnav.services.planner.actions import point_along
    from vmnav.services.planner.core import Planner
    from vmnav.services.planner.service import em_params, heading_params
    from vmnav.services.planner.strategies import HEADING_STRATEGIES, make_strategy
    from vmnav.shared import topics
    from vmnav.shared.bus import Envelope
    from vmnav.shared.geometry import polyline_length
    from vmnav.shared.messages import Goal, PoseEstimate
    from vmnav.shared.prior import load_prior
    from vmnav.shared.world import load_world

    cfg = load_config()
    pc = cfg.planner
    results: dict[str, Any] = {"positions": positions}
    table = Table(title="bench planner: utility evaluation per replan (ms, one core)",
                  box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("world", no_wrap=True)
    table.add_column("planner", no_wrap=True)
    for name, width in (("n", 3), ("cand", 4), ("wall", 5), ("p90", 5), ("CPU", 5), ("p90", 5),
                        ("A*", 5), ("search", 6)):
        table.add_column(name, justify="right", no_wrap=True, min_width=width)
    for world_name in worlds:
        world = load_world(world_name)
        prior = load_prior(prior_of(world_name, console))
        vmap = build(prior.graph, prior.occupancy, params_of(cfg), 0)
        route = np.array(world.explore, dtype=float)
        length = polyline_length(route)
        starts = [point_along(route, s)[:2]
                  for s in np.linspace(0, length, positions + 2)[1:-1]]
        graphs = [_graph_with_vehicle(prior.graph, p, heading, cfg) for p, heading in starts]
        results[world.name] = {}
        for strategy in ("em", "vm", "vm-rel", "vm-rel-search", *HEADING_STRATEGIES, "sd"):
            planner = Planner("planner", pc, make_strategy(
                strategy, pc.alpha_per_m, pc.utility_step_m,
                em_params(cfg) if strategy == "em" else None,
                heading_params(cfg) if strategy in HEADING_STRATEGIES else None),
                world.bounds_m, 0)
            utility, cpu, astar, search, ncand = [], [], [], [], []
            with threadpool_limits(1):
                for g in (1, 2, 3):
                    gx, gy = world.goal(g)
                    for k, ((p, heading), pg) in enumerate(zip(starts, graphs, strict=True)):
                        inbox = [Envelope.wrap(topics.SLAM_POSE, 0, PoseEstimate(
                            x_m=float(p[0]), y_m=float(p[1]), yaw_rad=float(heading),
                            covariance=(0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.001))),
                            Envelope.wrap(topics.SLAM_GRAPH, 0, pg)]
                        if planner.goal is None:
                            inbox += [Envelope.wrap(topics.GOAL, 0, Goal(
                                x_m=gx, y_m=gy, tolerance_m=world.goal_tolerance_m)),
                                Envelope.wrap(topics.SLAM_OCCUPANCY, 0, prior.occupancy),
                                Envelope.wrap(topics.VIRTUAL_MAP, 0, vmap)]
                        planner.set_goal(Goal(x_m=gx, y_m=gy, tolerance_m=world.goal_tolerance_m))
                        outs = planner.step(k, [e for e in inbox if e.topic in planner.inputs])
                        for e in outs:
                            if e.topic == topics.timing("planner"):
                                m = e.decode()
                                if m.name == "utility":
                                    utility.append(m.wall_s * 1e3)
                                elif m.name == "utility_cpu":
                                    cpu.append(m.wall_s * 1e3)
                                elif m.name == "astar":
                                    astar.append(m.wall_s * 1e3)
                                elif m.name == "search":
                                    search.append(m.wall_s * 1e3)
                            elif e.topic == topics.CANDIDATES:
                                ncand.append(len(e.decode().candidates))
            if not utility:
                console.print(f"{world.name} {strategy}: no replan succeeded")
                continue
            u = np.array(utility)
            per = float(np.median(u / np.array(ncand)))
            row = {"replans": len(u), "candidates_median": float(np.median(ncand)),
                   "utility_ms_median": float(np.median(u)),
                   "utility_ms_p90": float(np.percentile(u, 90)),
                   "utility_ms_per_candidate": per,
                   "utility_cpu_ms_median": float(np.median(cpu)),
                   "utility_cpu_ms_p90": float(np.percentile(cpu, 90)),
                   "astar_ms_median": float(np.median(astar))}
            if search:
                row["search_ms_median"] = float(np.median(search))
            results[world.name][strategy] = row
            table.add_row(world.name, strategy, str(len(u)), f"{row['candidates_median']:.0f}",
                          *(_ms(row[k]) for k in ("utility_ms_median", "utility_ms_p90",
                                                  "utility_cpu_ms_median", "utility_cpu_ms_p90",
                                                  "astar_ms_median")),
                          _ms(row["search_ms_median"]) if search else "-")
    console.print(table)
    return results


def _ms(v: float) -> str:
    """Milliseconds in four or five characters: 2667, 67.4, 0.447."""
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}" if v >= 10 else f"{v:.3f}"


def _graph_with_vehicle(graph: Any, xy: Any, heading: float, cfg: Any) -> Any:
    """`graph` with one keyframe more at the vehicle's position, tied by an odometry factor (the
    SLAM's noise) to the keyframe nearest it, as the SLAM's latest keyframe would be."""
    import gtsam
    import numpy as np

    from vmnav.shared.messages import Factor

    poses = np.asarray(graph.poses, dtype=float)
    j = int(np.argmin(np.hypot(*(poses[:, :2] - np.asarray(xy)).T)))
    pose = (float(xy[0]), float(xy[1]), float(heading))
    z = gtsam.Pose2(*poses[j]).between(gtsam.Pose2(*pose))
    key = max(graph.keys) + 1
    odo = tuple(np.diag(np.square(cfg.slam.odometry_sigmas)).reshape(-1))
    factor = Factor(kind="odometry", keys=(graph.keys[j], key),
                    measurement=(z.x(), z.y(), z.theta()), covariance=odo)
    return graph.model_copy(update={
        "keys": (*graph.keys, key), "stamps_ns": (*graph.stamps_ns, graph.stamps_ns[-1]),
        "poses": (*graph.poses, pose), "covariances": (*graph.covariances, graph.covariances[j]),
        "factors": (*graph.factors, factor)})
