"""The `vmnav` command line: argument parsing, launching and progress; no algorithms.

Every deliberate error (`VmnavError`) is printed as one line on stderr with a non-zero exit;
heavy imports happen inside the commands so that `vmnav --help` stays fast.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from vmnav.shared import __version__
from vmnav.shared.errors import VmnavError

app = typer.Typer(
    name="vmnav",
    help="Planning under uncertainty for AUVs using virtual maps: run, record, replay.",
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
bench_app = typer.Typer(help="Benchmarks: medians over repeated runs.", no_args_is_help=True)
app.add_typer(bench_app, name="bench", rich_help_panel="Measure")

console = Console(stderr=True)
out = Console()

RUNNER_HELP = "zenoh: one process per service over Zenoh; inproc: all in this process"


def _version(value: bool) -> None:
    if value:
        print(f"vmnav {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Show the version and exit.")] = False,
) -> None:
    pass


def _check_runner(value: str) -> str:
    from vmnav.shared.runs import RUNNERS

    if value not in RUNNERS:
        raise typer.BadParameter(f"choose one of {', '.join(RUNNERS)}")
    return value


def _check_speed(value: float) -> float:
    if value <= 0:
        raise typer.BadParameter("must be > 0 (use --fast for no pacing)")
    return value


# ---------------------------------------------------------------------------------------------
# Runs

def _check_world(value: str) -> str:
    from vmnav.shared.world import load_world

    try:
        load_world(value)
    except VmnavError as exc:
        raise typer.BadParameter(str(exc)) from None
    return value


EnvArg = Annotated[str, typer.Argument(callback=_check_world,
                                       help="world name (vmnav worlds) or a world .toml file")]
SeedOpt = Annotated[int, typer.Option(min=0, help="master seed")]
RunnerOpt = Annotated[str, typer.Option(callback=_check_runner, help=RUNNER_HELP)]
MaxSimOpt = Annotated[float, typer.Option(min=0.1, help="simulated seconds at most")]
ConfigOpt = Annotated[Path | None, typer.Option(help="TOML or JSON config file")]
JsonSummaryOpt = Annotated[bool, typer.Option("--json", help="print a JSON summary last")]
RunIdOpt = Annotated[str | None, typer.Option(help="namespace of the run [default: new]")]
ZenohConfigOpt = Annotated[Path | None, typer.Option(help="Zenoh JSON5 config: join a router "
                                                     "instead of hosting one")]
SpawnOpt = Annotated[bool, typer.Option("--spawn/--attach", help="start the service processes; "
                                        "--attach: they are started elsewhere (compose.yaml)")]


@app.command(rich_help_panel="Run")
def demo(
    runner: RunnerOpt = "zenoh",
    seed: SeedOpt = 0,
    record: Annotated[Path | None, typer.Option(help="MCAP file to write "
                                                "[default: recordings/demo-<seed>.mcap]")] = None,
    max_sim_time: MaxSimOpt = 60.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
) -> None:
    """Drive the toy plant to its target with the toy controller, recorded: the foundation's demo
    of the bus, the runners and the recorder (the real mission arrives with the planner)."""
    from vmnav.shared.config import load_config
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.recording import payload_digest
    from vmnav.shared.wiring import graph

    cfg = load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time},
                      zenoh={"config_file": zenoh_config} if zenoh_config else {})
    record = record or Path("recordings") / f"demo-{seed}.mcap"
    result = _run_with_progress("toy", graph("toy"), cfg, runner, record, run_id, spawn)
    if not spawn:
        console.print(f"run {run_id or 'toy'} finished; the recorder wrote {record}")
        return
    info = inspect_recording(record)
    status = result.status
    summary = {
        "graph": "toy",
        "runner": runner,
        "seed": seed,
        "reached": bool(status and status.state == "reached"),
        "sim_time_s": result.end_ns / 1e9,
        "distance_m": status.distance_m if status else 0.0,
        "messages": info.messages,
        "digest": payload_digest(record),
        "recording": str(record),
    }
    state = status.state if status else "no status"
    console.print(f"[bold]{state}[/] after {summary['sim_time_s']:.1f} s simulated, "
                  f"{summary['distance_m']:.1f} m travelled; {info.messages} messages in {record}")
    if json_out:
        print(json.dumps(summary))


def _run_with_progress(graph_name, services, cfg, runner, record,  # type: ignore[no-untyped-def]
                       run_id=None, spawn=True):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from vmnav.shared.runs import launch

    total = cfg.run.max_sim_time_s
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                  TextColumn("{task.completed:.1f}/{task.total:.0f} s sim"),
                  TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task(f"{graph_name} ({runner})", total=total, status="")

        def on_tick(t_ns: int, status) -> None:  # type: ignore[no-untyped-def]
            if (t_ns // cfg.run.tick_ns) % 10 == 0:
                text = (f"{status.state}, {status.distance_m:.1f} m, "
                        f"{status.distance_to_goal_m:.1f} m to go") if status else ""
                if status is not None and status.uncertainty >= 0:
                    text += f", det(Sigma)^(1/3) {status.uncertainty:.3f}"
                bar.update(task, completed=min(t_ns / 1e9, total), status=text)

        return launch(graph_name, services, cfg, runner, record, on_tick, run_id, spawn)


@app.command(rich_help_panel="Worlds")
def worlds(
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """The built-in environments: size, start and goals."""
    from vmnav.shared.world import builtin_worlds, load_world

    rows = []
    for name in builtin_worlds():
        w = load_world(name)
        rows.append({"name": name, "size_m": list(w.size_m),
                     "start": [w.start.x_m, w.start.y_m, w.start.yaw_deg],
                     "goals": [list(g) for g in w.goals], "structures": len(w.structures),
                     "explore_m": round(w.explore_length_m, 1),
                     "tradeoff": w.tradeoff.model_dump() if w.tradeoff else None,
                     "description": w.description})
    if json_out:
        print(json.dumps(rows))
        return
    table = Table("world", "size (m)", "start (x, y, yaw deg)", "goals 1, 2, 3", "structures")
    for r in rows:
        table.add_row(r["name"], "{:g} x {:g}".format(*r["size_m"]),
                      "({:g}, {:g}, {:g})".format(*r["start"]),
                      "  ".join("({:g}, {:g})".format(*g) for g in r["goals"]),
                      str(r["structures"]))
    out.print(table)


@app.command(rich_help_panel="Run")
def drive(
    env: EnvArg,
    route: Annotated[str, typer.Option(help="explore, goal1, goal2 or goal3 (a straight line)")]
    = "explore",
    pose_source: Annotated[str, typer.Option(help="truth: guidance on sim/truth (no SLAM)")]
    = "truth",
    runner: RunnerOpt = "zenoh",
    seed: SeedOpt = 0,
    record: Annotated[Path | None, typer.Option(help="MCAP file to write "
                                                "[default: recordings/drive-<env>-<seed>.mcap]")]
    = None,
    max_sim_time: MaxSimOpt = 3600.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
) -> None:
    """Drive a route of ENV in closed loop (sim + guidance/control) and record it."""
    import numpy as np

    from vmnav.services.control.service import route_of
    from vmnav.shared.analysis import (
        cross_track_errors,
        dead_reckoning_error,
        error_at_distance,
        load_run,
    )
    from vmnav.shared.config import load_config
    from vmnav.shared.wiring import graph
    from vmnav.shared.world import load_world

    if route not in ("explore", "goal1", "goal2", "goal3"):
        raise typer.BadParameter("use explore, goal1, goal2 or goal3", param_hint="--route")
    if pose_source not in ("truth", "slam"):
        raise typer.BadParameter("use truth or slam", param_hint="--pose-source")
    source = "slam/pose" if pose_source == "slam" else "sim/truth"
    cfg = load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time},
                      mission={"world": env, "route": route},
                      control={"pose_source": source},
                      zenoh={"config_file": zenoh_config} if zenoh_config else {})
    name = Path(env).stem
    record = record or Path("recordings") / f"drive-{name}-{seed}.mcap"
    services = graph("explore" if pose_source == "slam" else "drive")
    result = _run_with_progress("drive", services, cfg, runner, record, run_id, spawn)
    if not spawn:
        console.print(f"run {run_id or 'drive'} finished; the recorder wrote {record}")
        return
    run = load_run(record)
    world = load_world(env)
    xte = cross_track_errors(run.truth.xy[::10], route_of(world, cfg.mission))
    dr_distance, dr_error = dead_reckoning_error(run)
    status = result.status
    summary = {
        "env": name, "route": route, "runner": runner, "seed": seed,
        "state": status.state if status else "none", "reason": status.reason if status else "",
        "sim_time_s": result.end_ns / 1e9, "distance_m": run.truth.length_m,
        "cross_track_mean_m": float(np.mean(xte)), "cross_track_max_m": float(np.max(xte)),
        "dead_reckoning_error_at_100m_m": error_at_distance(dr_distance, dr_error, 100.0),
        "dead_reckoning_error_max_m": float(max(dr_error, default=0.0)),
        "recording": str(record),
    }
    console.print(
        f"[bold]{summary['state']}[/] {summary['reason']} after {summary['sim_time_s']:.0f} s "
        f"simulated, {summary['distance_m']:.0f} m; cross-track mean "
        f"{summary['cross_track_mean_m']:.2f} m, max {summary['cross_track_max_m']:.2f} m; "
        f"dead reckoning is {summary['dead_reckoning_error_at_100m_m']:.1f} m off after 100 m, "
        f"{summary['dead_reckoning_error_max_m']:.1f} m at worst; "
        f"recorded to {record}")
    if json_out:
        print(json.dumps(summary))


def _explore(env: str, seed: int, out_file: Path, runner: str, max_sim_time: float,
             config: Path | None) -> dict:  # type: ignore[type-arg]
    """Run the exploration of ENV and report its SLAM against the recorded truth."""
    from vmnav.shared.analysis import slam_report
    from vmnav.shared.config import load_config
    from vmnav.shared.wiring import graph

    cfg = load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time},
                      mission={"world": env, "route": "explore"},
                      control={"pose_source": "slam/pose"})
    result = _run_with_progress("explore", graph("explore"), cfg, runner, out_file)
    report = slam_report(out_file)
    summary = {"env": Path(env).stem, "seed": seed, "runner": runner,
               "state": result.status.state if result.status else "none",
               "sim_time_s": result.end_ns / 1e9, **report.to_json(),
               "recording": str(out_file)}
    console.print(
        f"[bold]{summary['state']}[/] after {summary['sim_time_s']:.0f} s simulated, "
        f"{report.distance_m:.0f} m; {report.keyframes} keyframes, {report.icp_factors} ICP "
        f"factors, loop closures {report.loops_accepted} accepted / {report.loops_rejected} "
        f"rejected; position RMSE: SLAM {report.slam_rmse_m:.2f} m online, "
        f"{report.graph_rmse_m:.2f} m in the final graph, dead reckoning "
        f"{report.dead_reckoning_rmse_m:.2f} m; worst accepted loop {report.worst_loop_error_m:.2f}"
        f" m off the truth; mean NEES {report.mean_nees:.2f} (2-DOF); recorded to {out_file}")
    return summary


def _exploration_path(env: str, seed: int) -> Path:
    return Path("recordings") / f"explore-{Path(env).stem}-{seed}.mcap"


@app.command(rich_help_panel="Run")
def explore(
    env: EnvArg,
    seed: SeedOpt = 0,
    out_file: Annotated[Path | None, typer.Option("--out", help="MCAP file to write "
                                                  "[default: recordings/explore-<env>-<seed>"
                                                  ".mcap]")] = None,
    runner: RunnerOpt = "zenoh",
    max_sim_time: MaxSimOpt = 3600.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
) -> None:
    """The prior exploration: drive ENV's exploration route with sonar SLAM in the loop
    (guidance on slam/pose), record it, and report SLAM against the recorded truth."""
    summary = _explore(env, seed, out_file or _exploration_path(env, seed), runner,
                       max_sim_time, config)
    if json_out:
        print(json.dumps(summary))


def _check_planner(value: str) -> str:
    from vmnav.services.planner.strategies import STRATEGIES

    if value == "em":
        raise typer.BadParameter("em (full belief propagation) is not written yet; use vm or sd")
    if value not in STRATEGIES:
        raise typer.BadParameter(f"choose one of {', '.join(STRATEGIES)}")
    return value


PlannerOpt = Annotated[str, typer.Option("--planner", callback=_check_planner,
                                         help="vm: virtual-map utility (the paper's); sd: "
                                         "shortest distance")]


def _check_goal_in_world(env: str, goal: int) -> tuple[float, float]:
    from shapely.geometry import Point

    from vmnav.shared.world import load_world

    world = load_world(env)
    gx, gy = world.goal(goal)
    x0, y0, x1, y1 = world.bounds_m
    if not (x0 <= gx <= x1 and y0 <= gy <= y1):
        raise typer.BadParameter(f"goal {goal} of {world.name} ({gx:g}, {gy:g}) lies outside "
                                 f"the world ({x0:g}..{x1:g} by {y0:g}..{y1:g} m)",
                                 param_hint="--goal")
    for shape in world.shapes():
        if shape.contains(Point(gx, gy)):
            raise typer.BadParameter(f"goal {goal} of {world.name} ({gx:g}, {gy:g}) lies inside "
                                     "a structure; move it in the world file",
                                     param_hint="--goal")
    return gx, gy


@app.command(rich_help_panel="Run")
def mission(
    env: EnvArg,
    goal: Annotated[int, typer.Option(min=1, max=3, help="the world's goal 1, 2 or 3")] = 1,
    planner: PlannerOpt = "vm",
    seed: SeedOpt = 0,
    prior: Annotated[Path | None, typer.Option(help="the prior exploration recording "
                                               "[default: recordings/explore-<env>-<seed>.mcap, "
                                               "explored first when missing]")] = None,
    runner: RunnerOpt = "zenoh",
    record: Annotated[Path | None, typer.Option(help="MCAP file to write [default: recordings/"
                                                "mission-<env>-<goal>-<planner>-<seed>.mcap]")]
    = None,
    max_sim_time: MaxSimOpt = 1800.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
) -> None:
    """Plan and drive to a goal of ENV under uncertainty, starting SLAM and the virtual map from
    a prior exploration; record it, draw it (PNG beside the recording) and report it.

    Exits 0 when the goal is reached, 1 when the mission failed or ran out of time."""
    from vmnav.shared.analysis import load_run, mission_report, mission_trace
    from vmnav.shared.config import load_config
    from vmnav.shared.prior import load_prior
    from vmnav.shared.wiring import graph

    _check_goal_in_world(env, goal)
    name = Path(env).stem
    if prior is None:
        prior = _exploration_path(env, seed)
        if not prior.exists():
            console.print(f"no exploration of {name} with seed {seed} yet: exploring first "
                          f"({prior})")
            _explore(env, seed, prior, runner, 3600.0, config)
    with console.status(f"reading the prior {prior}"):
        loaded = load_prior(prior)
    if loaded.world is not None and Path(loaded.world).stem != name:
        raise typer.BadParameter(f"{prior} explored {Path(loaded.world).stem}, not {name}",
                                 param_hint="--prior")
    cfg = load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time},
                      mission={"world": env, "route": "planner", "goal": goal,
                               "prior": str(prior)},
                      planner={"strategy": planner}, control={"pose_source": "slam/pose"},
                      zenoh={"config_file": zenoh_config} if zenoh_config else {})
    record = record or Path("recordings") / f"mission-{name}-{goal}-{planner}-{seed}.mcap"
    wall0 = time.perf_counter()
    result = _run_with_progress("mission", graph("mission"), cfg, runner, record, run_id, spawn)
    wall = time.perf_counter() - wall0
    if not spawn:
        console.print(f"run {run_id or 'mission'} finished "
                      f"({result.status.state if result.status else 'no status'}); the recorder "
                      f"wrote {record}")
        return
    run = load_run(record)
    trace = mission_trace(record, run=run)
    report = mission_report(record, run=run, trace=trace)
    status = result.status
    state = status.state if status else "none"
    png = _draw_mission(record, env, trace, f"{name}, goal {goal}, {planner} planner, seed {seed}")
    reason = status.reason if status else ""
    if state not in ("reached", "failed"):
        reason = {"time-limit": f"the time limit ({max_sim_time:g} s simulated) ran out",
                  "interrupted": "interrupted"}.get(result.stop_reason, result.stop_reason)
    summary = {"env": name, "goal": goal, "planner": planner, "seed": seed, "runner": runner,
               "reached": state == "reached", "state": state, "reason": reason,
               "sim_time_s": result.end_ns / 1e9, "wall_s": round(wall, 2), **report.to_json(),
               "prior": str(prior), "recording": str(record), "png": str(png)}
    console.print(
        f"[bold]{state}[/] {summary['reason']} after {summary['sim_time_s']:.0f} s simulated "
        f"({wall:.0f} s wall), {report.distance_m:.0f} m, {report.replans} replans "
        f"({report.revisits} place-revisiting), {report.loops_accepted} loop closures; pose "
        f"uncertainty det(Sigma)^(1/3) mean {report.uncertainty_mean:.3f}, max "
        f"{report.uncertainty_max:.3f}, final {report.uncertainty_final:.3f}; position RMSE "
        f"{report.rmse_m:.2f} m, final error {report.final_error_m:.2f} m; utility evaluation "
        f"{report.utility_ms_mean:.2f} ms per replan; recorded to {record}, drawn in {png}")
    if json_out:
        print(json.dumps(summary))
    if state != "reached":
        raise typer.Exit(1)


def _draw_mission(record: Path, env: str, trace, title: str) -> Path:  # type: ignore[no-untyped-def]
    """The mission's PNG beside its recording, with the candidates of its first replan that
    chose a place-revisiting action (else of its first replan)."""
    from vmnav.cli.plots import plot_mission
    from vmnav.shared import topics
    from vmnav.shared.recording import iter_envelopes
    from vmnav.shared.world import load_world

    vmap = shown = first = None
    for env_ in iter_envelopes(record):
        if env_.topic == topics.VIRTUAL_MAP and vmap is None:
            vmap = env_.decode()
        elif env_.topic == topics.CANDIDATES:
            c = env_.decode()
            first = first or c
            if shown is None and c.candidates and c.candidates[c.chosen].kind == "pr":
                shown = c
    png = record.with_suffix(".png")
    return plot_mission(vmap, load_world(env), trace, shown or first, title, png)


@app.command(rich_help_panel="Recordings")
def replan(
    file: Annotated[Path, typer.Argument(help="a mission recording (vmnav mission)")],
    planner: Annotated[str | None, typer.Option("--planner", help="vm or sd "
                                                "[default: the recorded one]")] = None,
    out_file: Annotated[Path | None, typer.Option("--out", help="recording of the new planner "
                                                  "outputs [default: FILE.replan-<planner>"
                                                  ".mcap]")] = None,
    json_out: JsonSummaryOpt = False,
) -> None:
    """Re-plan a mission offline: feed its recorded planner inputs, tick by tick, to a fresh
    planner, write the new planner outputs to a recording, and compare every replan's decision
    with the recorded one. With the recorded planner and config they must all be equal (exit 1
    if not); with another planner the table shows where it would have chosen differently."""
    from rich.progress import Progress

    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.offline import rerun
    from vmnav.shared.recording import RecordingWriter, iter_envelopes, read_metadata
    from vmnav.shared.wiring import RunContext

    cfg = recorded_config(file)
    if cfg is None:
        raise RecordingError(f"{file} has no vmnav.config metadata: not a vmnav run")
    if cfg.mission.route != "planner":
        raise RecordingError(f"{file} is not a mission recording (its route is "
                             f"{cfg.mission.route!r}); record one with vmnav mission")
    recorded_planner = cfg.planner.strategy
    planner = _check_planner(planner) if planner else recorded_planner
    new_cfg = cfg.with_overrides(planner={"strategy": planner})
    out_file = out_file or file.with_suffix(f".replan-{planner}.mcap")
    watched = (topics.PATH, topics.CANDIDATES)
    recorded = [e for e in iter_envelopes(file) if e.topic in watched and e.publisher == "planner"]
    ctx = RunContext("replan", new_cfg, ("planner",))
    meta = read_metadata(file)
    meta["vmnav.config"] = {"json": new_cfg.to_json()}
    meta["vmnav.replan"] = {"source": str(file), "planner": planner,
                            "recorded_planner": recorded_planner}
    writer = RecordingWriter(out_file, meta)
    new: list = []  # type: ignore[type-arg]
    try:
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task("re-planning", total=None)

            def on_tick(k: int, n: int) -> None:
                if k % 100 == 0:
                    bar.update(task, completed=k, total=n)

            for env in rerun(file, "planner", ctx, on_tick):
                writer.write(env)
                if env.topic in watched:
                    new.append(env)
    finally:
        writer.close()

    def decisions(envs: list) -> dict[int, tuple[int, object]]:  # type: ignore[type-arg]
        return {m.replan: (e.stamp_ns, m) for e in envs if e.topic == topics.PATH
                for m in [e.decode()]}

    old_d, new_d = decisions(recorded), decisions(new)
    identical = [(e.topic, e.stamp_ns, e.payload) for e in recorded] == [
        (e.topic, e.stamp_ns, e.payload) for e in new]
    rows = []
    for n in sorted(set(old_d) | set(new_d)):
        o, w = old_d.get(n), new_d.get(n)

        def show(d) -> str:  # type: ignore[no-untyped-def]
            if d is None:
                return "-"
            m = d[1]
            return f"{m.kind} ({m.waypoint[0]:.1f}, {m.waypoint[1]:.1f})" if m.kind != "none" \
                else f"failed: {m.reason}"

        same = o is not None and w is not None and o[0] == w[0] and o[1] == w[1]
        rows.append({"replan": n, "t_s": (o or w)[0] / 1e9, "recorded": show(o), "new": show(w),
                     "same": same})
    table = Table("replan", "t (s)", f"recorded ({recorded_planner})", f"new ({planner})", "same")
    for r in rows:
        table.add_row(str(r["replan"]), f"{r['t_s']:.1f}", r["recorded"], r["new"],
                      "yes" if r["same"] else "[bold]no[/]")
    out.print(table)
    differ = sum(not r["same"] for r in rows)
    console.print(f"{len(rows) - differ} of {len(rows)} replans chose the same; outputs "
                  f"{'identical to' if identical else 'differ from'} the recording's; "
                  f"written to {out_file}")
    if json_out:
        print(json.dumps({"recording": str(file), "planner": planner,
                          "recorded_planner": recorded_planner, "replans": len(rows),
                          "same": len(rows) - differ, "identical": identical,
                          "out": str(out_file), "decisions": rows}))
    if planner == recorded_planner and not identical:
        console.print("[bold red]error:[/] the same planner and config decided differently: "
                      "the planner is not deterministic")
        raise typer.Exit(1)


@app.command(rich_help_panel="Recordings")
def vmap(
    file: Annotated[Path, typer.Argument(help="a recording with slam/graph and slam/occupancy "
                                         "(an exploration, say)")],
    out_file: Annotated[Path | None, typer.Option("--out", help="recording to write with "
                                                  "map/virtual [default: FILE.vmap.mcap]")] = None,
    png: Annotated[Path | None, typer.Option(help="PNG to draw [default: beside --out]")] = None,
) -> None:
    """Build the virtual map from the last slam/graph and slam/occupancy of a recording, write
    it as a recording with map/virtual, and draw it."""
    import numpy as np

    from vmnav.cli.plots import plot_virtual_map
    from vmnav.services.mapper.builder import build
    from vmnav.services.mapper.service import params_of
    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.bus import Envelope
    from vmnav.shared.config import load_config
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.recording import RecordingWriter, iter_envelopes, read_metadata
    from vmnav.shared.world import WorldError, load_world

    last: dict[str, Envelope] = {}
    for env in iter_envelopes(file):
        if env.topic in (topics.SLAM_GRAPH, topics.SLAM_OCCUPANCY):
            last[env.topic] = env
    missing = [t for t in (topics.SLAM_GRAPH, topics.SLAM_OCCUPANCY) if t not in last]
    if missing:
        raise RecordingError(f"{file} has no {' or '.join(missing)}: record an exploration "
                             "first (vmnav explore ENV)")
    cfg = recorded_config(file) or load_config()
    graph, occupancy = last[topics.SLAM_GRAPH].decode(), last[topics.SLAM_OCCUPANCY].decode()
    stamp = max(e.stamp_ns for e in last.values())
    with console.status("building the virtual map"):
        t0 = time.perf_counter()
        vm = build(graph, occupancy, params_of(cfg), stamp)
        wall = time.perf_counter() - t0
    out_file = out_file or file.with_suffix(".vmap.mcap")
    meta = read_metadata(file)
    meta["vmnav.vmap"] = {"source": str(file), "keyframes": str(len(graph.keys))}
    writer = RecordingWriter(out_file, meta)
    writer.write(Envelope(topics.VIRTUAL_MAP, stamp, vm.encode(), "mapper", 0))
    writer.close()
    try:
        world = load_world(cfg.mission.world)
    except WorldError:
        world = None
    png = png or out_file.with_suffix(".png")
    plot_virtual_map(vm, world, np.array(graph.poses)[:, :2], png)
    observed = int((vm.logdet < np.log(cfg.mapper.prior_sigma_m**4) - 1e-9).sum())
    console.print(f"virtual map {vm.cov_xx.shape[1]} x {vm.cov_xx.shape[0]} cells of "
                  f"{vm.resolution_m:g} m from {len(graph.keys)} keyframes in {wall:.2f} s; "
                  f"{observed} cells observed; wrote {out_file} and {png}")


@app.command(rich_help_panel="Recordings")
def plot(
    file: Annotated[Path, typer.Argument(help="an MCAP recording of a drive or a mission")],
    out_png: Annotated[Path | None, typer.Option("--out", help="PNG to write "
                                                 "[default: beside FILE]")] = None,
    allow_truncated: Annotated[bool, typer.Option(help="draw the readable part of a file "
                                                  "cut short")] = False,
) -> None:
    """Draw a recording: structures, true path, estimated path when present, sonar coverage."""
    from vmnav.cli.plots import plot_run
    from vmnav.shared.analysis import load_run
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.world import load_world

    inspect_recording(file, allow_truncated)  # a bad file fails here with its one-line error
    run = load_run(file, allow_truncated)
    if run.config is None or len(run.truth.xy) == 0:
        raise RecordingError(f"{file}: no vmnav config or no sim/truth in it: nothing to draw")
    png = plot_run(run, load_world(run.config.mission.world), out_png or file.with_suffix(".png"))
    console.print(f"wrote {png}")


@app.command(rich_help_panel="Run")
def service(
    name: Annotated[str, typer.Argument(help="the service to run, e.g. recorder")],
    namespace: Annotated[str, typer.Option(help="the run id to join")] = "default",
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file")] = None,
    connect: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to")] = None,
    manifest_timeout: Annotated[float, typer.Option(help="seconds to wait for the run")] = 60.0,
) -> None:
    """Run one service as its own process, joining run NAMESPACE over Zenoh (the launcher of a
    Zenoh run starts these itself)."""
    from vmnav.shared.wiring import spec
    from vmnav.shared.zenoh_runner import serve

    spec(name)  # an unknown service is a clear error before any network work
    raise typer.Exit(serve(name, namespace, connect or [], zenoh_config, manifest_timeout))


# ---------------------------------------------------------------------------------------------
# Recordings


FileArg = Annotated[Path, typer.Argument(help="an MCAP recording")]


@app.command(rich_help_panel="Recordings")
def inspect(
    file: FileArg,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
    allow_truncated: Annotated[bool, typer.Option(help="report the readable part of a file "
                                                  "cut short instead of failing")] = False,
) -> None:
    """Topics, schemas, message counts, rates, simulated duration and metadata of a recording."""
    from vmnav.shared.recording import inspect as inspect_recording

    info = inspect_recording(file, allow_truncated)
    if json_out:
        print(json.dumps(info.to_json()))
        return
    head = f"{file}: {info.messages} messages over {info.duration_s:.2f} s simulated"
    out.print(head + (" [red](truncated)[/]" if info.truncated else ""))
    table = Table("topic", "publisher", "schema", "encoding", "count", "rate Hz")
    for c in info.channels:
        table.add_row(c.topic, c.publisher, c.schema_name, c.message_encoding, str(c.count),
                      f"{c.rate_hz:.2f}")
    out.print(table)
    for name, data in info.metadata.items():
        shown = {k: (v if len(v) < 80 else v[:77] + "...") for k, v in data.items()}
        out.print(f"[bold]{name}[/] {shown}")


@app.command(rich_help_panel="Recordings")
def digest(
    file: FileArg,
    include_timing: Annotated[bool, typer.Option(help="include wall-clock timing topics")] = False,
) -> None:
    """SHA-256 of a recording's payloads (stamp order): equal digests, identical runs."""
    from vmnav.shared.recording import payload_digest

    print(payload_digest(file, include_timing))


def _zenoh_session(mode: str, listen: list[str], connect: list[str],
                   zenoh_config: Path | None):  # type: ignore[no-untyped-def]
    from vmnav.shared.zenoh_runner import open_session, session_config

    return open_session(session_config(mode, listen, connect, zenoh_config))


DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@app.command(rich_help_panel="Recordings")
def replay(
    file: FileArg,
    speed: Annotated[float, typer.Option(callback=_check_speed,
                                         help="simulated seconds per wall second")] = 1.0,
    fast: Annotated[bool, typer.Option(help="publish as fast as the bus takes it")] = False,
    namespace: Annotated[str | None, typer.Option(help="run id to publish under "
                                                  "[default: the recording's]")] = None,
    connect: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to "
                                                      f"[default: {DEFAULT_ENDPOINT}]")] = None,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file")] = None,
    wait: Annotated[float, typer.Option(help="seconds to wait for a subscriber")] = 10.0,
) -> None:
    """Republish a recording on Zenoh in stamp order."""
    from rich.progress import Progress

    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.replay import recorded_namespace
    from vmnav.shared.replay import replay as do_replay

    info = inspect_recording(file)  # a bad file fails here, before any network work
    ns = namespace or recorded_namespace(file)
    connect = connect or ([] if zenoh_config else [DEFAULT_ENDPOINT])
    session = _zenoh_session("peer", ["tcp/127.0.0.1:0"], connect, zenoh_config)
    try:
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task(f"replay {file.name}", total=info.messages)
            n = do_replay(file, session, ns, None if fast else speed, wait,
                          lambda i, total: bar.update(task, completed=i))
    finally:
        session.close()
    console.print(f"replayed {n} messages under vmnav/{ns}/")


@app.command(rich_help_panel="Recordings")
def record(
    namespace: Annotated[str, typer.Option(help="run id to record")],
    out_file: Annotated[Path, typer.Option("--out", help="MCAP file to write")],
    listen: Annotated[list[str] | None, typer.Option(help="endpoint to listen on as a router "
                                                     f"[default: {DEFAULT_ENDPOINT}]")] = None,
    connect: Annotated[list[str] | None, typer.Option(help="endpoint to connect to instead")]
    = None,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file")] = None,
    idle_timeout: Annotated[float | None, typer.Option(help="stop after this many seconds "
                                                       "without a message")] = None,
) -> None:
    """Record everything published under a namespace (a replay, a run you did not launch) until
    the stream ends or Ctrl-C."""
    import signal
    import threading

    from vmnav.shared.replay import record_namespace

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if connect:
        session = _zenoh_session("peer", ["tcp/127.0.0.1:0"], connect, zenoh_config)
    else:
        session = _zenoh_session("router", listen or [DEFAULT_ENDPOINT], [], zenoh_config)
    try:
        n = record_namespace(session, namespace, out_file, stop, idle_timeout_s=idle_timeout)
    finally:
        session.close()
    console.print(f"recorded {n} messages to {out_file}")


@bench_app.command("bus")
def bench_bus(
    ticks: Annotated[int, typer.Option(min=10, help="ticks per lockstep run")] = 1000,
    repeats: Annotated[int, typer.Option(min=1, help="repeated runs per figure")] = 5,
    messages: Annotated[int, typer.Option(min=10, help="messages per throughput run")] = 2000,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Lockstep ticks/s with 6 services under both runners; publish -> receive throughput for
    1 KB and 100 KB payloads between two processes."""
    from vmnav.cli.bench import bench_bus as run_bench

    results = run_bench(ticks, repeats, messages, console)
    if json_out:
        print(json.dumps(results))


@bench_app.command("sim")
def bench_sim(
    world: Annotated[str, typer.Option(callback=_check_world, help="world to simulate")]
    = "marina",
    sim_seconds: Annotated[float, typer.Option(min=1.0, help="simulated seconds per run")] = 120.0,
    repeats: Annotated[int, typer.Option(min=1, help="repeated runs")] = 5,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Simulator speed on one core: real-time factor, vehicle steps/s, sonar images/s."""
    from vmnav.cli.bench import bench_sim as run_bench

    results = run_bench(world, sim_seconds, repeats, console)
    if json_out:
        print(json.dumps(results))


@bench_app.command("mapper")
def bench_mapper(
    worlds: Annotated[list[str] | None, typer.Option("--world", help="worlds whose "
                                                     "exploration priors to build from")] = None,
    repeats: Annotated[int, typer.Option(min=1, help="repeated builds")] = 5,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Virtual-map build time for the environments' priors (explored first when missing) and a
    synthetic 1000-keyframe prior over 300 x 200 m."""
    from vmnav.cli.bench import bench_mapper as run_bench

    for w in worlds or []:
        _check_world(w)
    results = run_bench(worlds if worlds is not None else ["marina", "fish-farm",
                                                           "bridge-tunnel"], repeats, console)
    if json_out:
        print(json.dumps(results))


@bench_app.command("planner")
def bench_planner(
    worlds: Annotated[list[str] | None, typer.Option("--world", help="worlds to plan in "
                                                     "[default: all three]")] = None,
    positions: Annotated[int, typer.Option(min=1, help="replan positions along each "
                                           "exploration route (each to all three goals)")] = 20,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Per replan: utility evaluation time of all candidates (the paper's Table I measure) and
    A* time, VM and SD, on each world's prior (explored first when missing)."""
    from vmnav.cli.bench import bench_planner as run_bench

    for w in worlds or []:
        _check_world(w)
    results = run_bench(worlds or ["marina", "fish-farm", "bridge-tunnel"], positions, console)
    if json_out:
        print(json.dumps(results))


@bench_app.command("slam")
def bench_slam(
    world: Annotated[str, typer.Option(callback=_check_world, help="whose exploration to "
                                       "replay (explored first when missing)")] = "marina",
    laps: Annotated[int, typer.Option(min=1, help="times the sensor stream is fed")] = 3,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """SLAM time per keyframe on one core, median and p99 around 100, 500 and 1000 keyframes:
    the keyframe update (registration, iSAM2, marginals, PCM), each loop-verification stage
    (one per tick between keyframes), their sum per keyframe, and the map update."""
    from vmnav.cli.bench import bench_slam as run_bench

    results = run_bench(world, laps, console)
    if json_out:
        print(json.dumps(results))


def main() -> None:
    try:
        app()
    except VmnavError as exc:
        console.print(f"[red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
