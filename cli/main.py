"""The `vmnav` command line: argument parsing, launching and progress; no algorithms.

Every deliberate error (`VmnavError`) is printed as one line on stderr with a non-zero exit;
heavy imports happen inside the commands so that `vmnav --help` stays fast.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.console import Console
from rich.table import Table

from vmnav.cli.experiment import experiment_app
from vmnav.cli.live import FoxgloveOpt
from vmnav.cli.rerun import rerun_app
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
app.add_typer(experiment_app, name="experiment", rich_help_panel="Run")
app.add_typer(rerun_app)  # rerun, replan, vmap

console = Console(stderr=True)
out = Console()

RUNNER_HELP = "zenoh: one process per service over Zenoh; inproc: all in this process"


def _dflt(text: str) -> str:
    """A default the help cannot show by itself (None standing for a derived path, say), written
    so that the rich help renderer prints it instead of eating the brackets as markup."""
    return f" \\[default: {text}]"


def _print_json(data: object) -> None:
    """Strict JSON on stdout: a figure a short run could not measure (NaN) is null."""
    import math

    def clean(v: object) -> object:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    print(json.dumps(clean(data), allow_nan=False))


def _claim(outputs: list, force: bool) -> None:  # type: ignore[type-arg]
    """Check the files a command will write before its work starts, and say where they go."""
    from vmnav.cli.paths import claim

    claim(outputs, force, lambda text: console.print(text, highlight=False, soft_wrap=True))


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
ConfigOpt = Annotated[Path | None, typer.Option(help="TOML or JSON config file (vmnav config "
                                               "shows what it resolves to)"
                                               + _dflt("none: the built-in defaults and "
                                                       "VMNAV_* environment variables"))]
JsonSummaryOpt = Annotated[bool, typer.Option("--json", help="print a JSON summary last")]
RunIdOpt = Annotated[str | None, typer.Option(help="namespace of the run"
                                              + _dflt("a new one, <graph>-<8 hex digits>"))]
ZenohConfigOpt = Annotated[Path | None, typer.Option(help="Zenoh JSON5 config: join a router "
                                                     "instead of hosting one"
                                                     + _dflt("none: host a router on "
                                                             "127.0.0.1"))]
SpawnOpt = Annotated[bool, typer.Option("--spawn/--attach", help="start the service processes; "
                                        "--attach: they are started elsewhere (compose.yaml)")]
ForceOpt = Annotated[bool, typer.Option("--force", help="replace output files that exist; without "
                                        "it only files named on the command line are replaced")]


def _record_opt(default: str) -> object:
    """--record, the one name of the recording a run command writes (--out: its alias)."""
    return typer.Option("--record", "--out", help="MCAP file to write (replaced if it exists)"
                        + _dflt(default))


def _ending(state: str, stop_reason: str) -> str:
    """How a run ended, in words: reached or failed as the supervisor says, else why it stopped
    (a run still 'running' at its time limit did not fail)."""
    if state in ("reached", "failed"):
        return state
    return {"time-limit": "stopped at the time limit",
            "interrupted": "interrupted"}.get(stop_reason, state)


@app.command(rich_help_panel="Run")
def demo(
    runner: RunnerOpt = "zenoh",
    seed: SeedOpt = 0,
    record: Annotated[Path | None, _record_opt("demo-SEED.mcap in recordings/")] = None,
    max_sim_time: MaxSimOpt = 60.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
    force: ForceOpt = False,
) -> None:
    """Drive a toy plant to its target with a toy controller, recorded: a check in seconds that
    the bus, the runners and the recorder work here (the vehicle pipeline: vmnav drive, explore,
    mission)."""
    from vmnav.cli.paths import Output
    from vmnav.shared.config import load_config
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.recording import payload_digest
    from vmnav.shared.wiring import graph

    cfg = load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time},
                      zenoh={"config_file": zenoh_config} if zenoh_config else {})
    named = record is not None
    record = record or Path("recordings") / f"demo-{seed}.mcap"
    if spawn:  # attached: the recorder runs elsewhere and writes there
        _claim([Output(record, named, "--record")], force)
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
        _print_json(summary)


def _run_with_progress(graph_name, services, cfg, runner, record,  # type: ignore[no-untyped-def]
                       run_id=None, spawn=True, command=None):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from vmnav.cli.live import launch_watched as launch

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

        return launch(graph_name, services, cfg, runner, record, on_tick, run_id, spawn, command)


@app.command(rich_help_panel="Worlds")
def worlds(
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """The built-in environments: size, start and goals, in the map frame (ENU: x east, y north;
    yaw counter-clockwise from +x, so 0 deg faces east and 90 deg north)."""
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
        _print_json(rows)
        return
    table = Table(box=box.SIMPLE_HEAD, caption="map frame ENU, metres (rounded here; --json: "
                  "exact): x east, y north; yaw "
                  "counter-clockwise from +x (east); compass heading = (90 - yaw) mod 360",
                  caption_justify="left")
    for head in ("world", "size (m)", "start (m)", "yaw (deg)", "goals (m)", "parts"):
        table.add_column(head, no_wrap=True)
    for r in rows:
        table.add_row(r["name"], "{:g} x {:g}".format(*r["size_m"]),
                      "({:.0f}, {:.0f})".format(*r["start"][:2]), f"{r['start'][2]:.0f}",
                      "\n".join(f"{i}: ({g[0]:.0f}, {g[1]:.0f})"
                                for i, g in enumerate(r["goals"], start=1)),
                      str(r["structures"]))
    out.print(table)


@app.command("config", rich_help_panel="Worlds")
def config_command(
    key: Annotated[str | None, typer.Argument(help="a section (planner) or one key "
                                              "(planner.alpha_per_m)" + _dflt("everything"))]
    = None,
    config: ConfigOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON (with each value's "
                                           "description)")] = False,
) -> None:
    """The resolved configuration a run starts from: every value with its unit and where it
    came from (default, the --config file, or a VMNAV_* environment variable); a run command's
    own flags (--seed, --max-sim-time, ...) override these."""
    from vmnav.cli.config_cmd import config_rows, show
    from vmnav.shared.errors import ConfigError

    rows = config_rows(config, key)
    if not rows:
        raise ConfigError(f"no config section or key {key!r}; see vmnav config")
    if json_out:
        _print_json(rows)
        return
    heads = ("key", "value", "unit", "source") + (("description",) if out.width >= 140 else ())
    table = Table(box=box.SIMPLE_HEAD)
    for head in heads:
        table.add_column(head, overflow="fold")
    for r in rows:
        table.add_row(*(show(r["value"]) if h == "value" else r[h] for h in heads))
    out.print(table)


@app.command(rich_help_panel="Run")
def drive(
    env: EnvArg,
    route: Annotated[str, typer.Option(help="explore: the world's exploration route; goal1, "
                                       "goal2, goal3: a straight line from the start")]
    = "explore",
    pose_source: Annotated[str, typer.Option(help="truth: guidance on sim/truth, no SLAM; slam: "
                                             "guidance on slam/pose with SLAM in the loop")]
    = "truth",
    runner: RunnerOpt = "zenoh",
    seed: SeedOpt = 0,
    record: Annotated[Path | None, _record_opt("drive-ENV-SEED.mcap in recordings/")] = None,
    max_sim_time: MaxSimOpt = 3600.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
    force: ForceOpt = False,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Drive a route of ENV in closed loop (sim + guidance/control) and record it; report the
    cross-track error and how far plain dead reckoning (DVL + IMU) drifts from the truth."""
    import numpy as np

    from vmnav.cli.paths import Output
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
    named = record is not None
    record = record or Path("recordings") / f"drive-{name}-{seed}.mcap"
    if spawn:
        _claim([Output(record, named, "--record")], force)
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
    dr_100 = error_at_distance(dr_distance, dr_error, 100.0)
    summary = {
        "env": name, "route": route, "runner": runner, "seed": seed,
        "state": status.state if status else "none", "reason": status.reason if status else "",
        "sim_time_s": result.end_ns / 1e9, "distance_m": run.truth.length_m,
        "cross_track_mean_m": float(np.mean(xte)), "cross_track_max_m": float(np.max(xte)),
        "dead_reckoning_error_at_100m_m": None if np.isnan(dr_100) else dr_100,
        "dead_reckoning_error_max_m": float(max(dr_error, default=0.0)),
        "recording": str(record),
    }
    worst = summary["dead_reckoning_error_max_m"]
    drift = (f"{dr_100:.1f} m off after 100 m, {worst:.1f} m at worst"
             if summary["dead_reckoning_error_at_100m_m"] is not None
             else f"{worst:.1f} m off at worst (the run did not reach 100 m)")
    state = _ending(summary["state"], result.stop_reason)
    console.print(
        f"[bold]{state}[/]{' ' + summary['reason'] if summary['reason'] else ''} after "
        f"{summary['sim_time_s']:.0f} s simulated, {summary['distance_m']:.0f} m; cross-track mean "
        f"{summary['cross_track_mean_m']:.2f} m, max {summary['cross_track_max_m']:.2f} m; "
        f"dead reckoning {drift}; recorded to {record}")
    if json_out:
        _print_json(summary)


def _explore(env: str, seed: int, out_file: Path, runner: str, max_sim_time: float,
             config: Path | None) -> dict:  # type: ignore[type-arg]
    """Run the exploration of ENV and report its SLAM against the recorded truth."""
    from vmnav.shared.missions import run_exploration

    # the command that makes this exploration by itself (a mission may be running it first)
    command = (f"vmnav explore {env} --seed {seed} --record {out_file} --runner {runner} "
               f"--max-sim-time {max_sim_time:g}" + (f" --config {config}" if config else ""))
    summary, report = run_exploration(env, seed, out_file, runner, max_sim_time, config,
                                      _run_with_progress, command)
    state = _ending(summary["state"], summary["stop_reason"])
    worst = (f"worst accepted loop {report.worst_loop_error_m:.2f} m off the truth"
             if report.loops_accepted else "no loop accepted")
    console.print(
        f"[bold]{state}[/] after {summary['sim_time_s']:.0f} s simulated, "
        f"{report.distance_m:.0f} m; {report.keyframes} keyframes, {report.icp_factors} ICP "
        f"factors, loop closures {report.loops_accepted} accepted / {report.loops_rejected} "
        f"rejected; position RMSE: SLAM {report.slam_rmse_m:.2f} m online, "
        f"{report.graph_rmse_m:.2f} m in the final graph, dead reckoning "
        f"{report.dead_reckoning_rmse_m:.2f} m; {worst}; mean NEES {report.mean_nees:.2f} "
        f"(2-DOF); recorded to {out_file}")
    return summary


def _exploration_path(env: str, seed: int) -> Path:
    return Path("recordings") / f"explore-{Path(env).stem}-{seed}.mcap"


def _claim_priors(worlds: list[str]) -> None:
    """A benchmark explores the worlds whose seed-0 prior is missing: check where it writes."""
    from vmnav.cli.paths import Output

    _claim([Output(_exploration_path(w, 0), False, "--world") for w in worlds
            if not _exploration_path(w, 0).exists()], False)


@app.command(rich_help_panel="Run")
def explore(
    env: EnvArg,
    seed: SeedOpt = 0,
    out_file: Annotated[Path | None,
                        _record_opt("explore-ENV-SEED.mcap in recordings/, the prior a "
                                    "mission looks for")] = None,
    runner: RunnerOpt = "zenoh",
    max_sim_time: MaxSimOpt = 3600.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    force: ForceOpt = False,
    foxglove: FoxgloveOpt = None,
) -> None:
    """The prior exploration: drive ENV's exploration route with sonar SLAM in the loop, record
    it, and report SLAM against the recorded truth. Guidance steers on the truth, as the paper's
    teleoperated explorations did (SLAM sees only the sensors; `mission.explore_steer_on = "slam"`
    steers on its estimate). The marina's route is 2.3 km, about 38 minutes simulated."""
    from vmnav.cli.paths import Output

    path = out_file or _exploration_path(env, seed)
    _claim([Output(path, out_file is not None, "--record")], force)
    summary = _explore(env, seed, path, runner, max_sim_time, config)
    if json_out:
        _print_json(summary)


def _check_planner(value: str) -> str:
    from vmnav.services.planner.strategies import STRATEGIES

    if value not in STRATEGIES:
        raise typer.BadParameter(f"choose one of {', '.join(STRATEGIES)}")
    return value


PlannerOpt = Annotated[str, typer.Option("--planner", callback=_check_planner,
                                         help="vm: virtual-map utility (the paper's); "
                                         "vm-rel: its cells counted relative to the map's best "
                                         "cell; sd: shortest distance; em: belief propagation "
                                         "per candidate (the paper's EM baseline)")]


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
    prior: Annotated[Path | None, typer.Option(
        help="the prior exploration recording"
        + _dflt("explore-ENV-SEED.mcap in recordings/; when it is missing, a full "
                "exploration (vmnav explore) runs first: about 24 min simulated, minutes of "
                "wall time"))]
    = None,
    runner: RunnerOpt = "zenoh",
    record: Annotated[Path | None,
                      _record_opt("mission-ENV-GOAL-PLANNER-SEED.mcap in recordings/, and "
                                  "its PNG beside it")] = None,
    max_sim_time: MaxSimOpt = 1800.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
    force: ForceOpt = False,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Plan and drive to a goal of ENV under uncertainty, starting SLAM and the virtual map from
    a prior exploration; record it, draw it (PNG beside the recording) and report it.

    Exits 0 when the goal is reached, 1 when the mission failed or ran out of time."""
    from vmnav.cli.paths import Output
    from vmnav.shared.missions import run_mission
    from vmnav.shared.prior import load_prior

    _check_goal_in_world(env, goal)
    name = Path(env).stem
    named = record is not None
    record = record or Path("recordings") / f"mission-{name}-{goal}-{planner}-{seed}.mcap"
    outputs = [Output(record, named, "--record"), Output(record.with_suffix(".png"), named,
                                                         "--record")] if spawn else []
    explore_first = prior is None and not _exploration_path(env, seed).exists()
    if explore_first:  # checked before the exploration; else once the prior is known good
        _claim([Output(_exploration_path(env, seed), False, "--prior"), *outputs], force)
    if prior is None:
        prior = _exploration_path(env, seed)
        if not prior.exists():
            console.print(f"no exploration of {name} with seed {seed} yet: exploring first "
                          f"({prior}; --prior F starts from another one)")
            _explore(env, seed, prior, runner, 3600.0, config)
    with console.status(f"reading the prior {prior}"):
        loaded = load_prior(prior)
    if loaded.world is not None and Path(loaded.world).stem != name:
        raise typer.BadParameter(f"{prior} explored {Path(loaded.world).stem}, not {name}",
                                 param_hint="--prior")
    if not explore_first:
        _claim(outputs, force)
    title = f"{name}, goal {goal}, {planner} planner, seed {seed}"
    outcome = run_mission(env, goal, planner, seed, prior, runner, record, max_sim_time, config,
                          zenoh_config, run_id, spawn, _run_with_progress,
                          lambda rec, trace: _draw_mission(rec, env, trace, title))
    result, wall, summary, report = outcome.result, outcome.wall_s, outcome.summary, outcome.report
    if summary is None or report is None:
        console.print(f"run {run_id or 'mission'} finished "
                      f"({result.status.state if result.status else 'no status'}); the recorder "
                      f"wrote {record}")
        return
    state, png = summary["state"], summary["png"]
    console.print(
        f"[bold]{state if state in ('reached', 'failed') else 'stopped:'}[/] "
        f"{summary['reason']} after {summary['sim_time_s']:.0f} s simulated "
        f"({wall:.0f} s wall), {report.distance_m:.0f} m, {report.replans} replans "
        f"({report.revisits} place-revisiting), {report.loops_accepted} loop closures; pose "
        f"uncertainty det(Sigma)^(1/3) mean {report.uncertainty_mean:.3f}, max "
        f"{report.uncertainty_max:.3f}, final {report.uncertainty_final:.3f}; position RMSE "
        f"{report.rmse_m:.2f} m, final error {report.final_error_m:.2f} m; utility evaluation "
        f"{report.utility_ms_mean:.2f} ms per replan; recorded to {record}, drawn in {png}")
    if json_out:
        _print_json(summary)
    if state != "reached":
        raise typer.Exit(1)


def _draw_mission(record: Path, env: str, trace, title: str) -> Path:  # type: ignore[no-untyped-def]
    """The mission's PNG beside its recording, with the candidates of its first replan that
    chose a place-revisiting action (else of its first replan)."""
    import numpy as np

    from vmnav.cli.plots import plot_mission
    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.recording import iter_envelopes
    from vmnav.shared.world import load_world

    vmap = shown = first = None
    for env_ in iter_envelopes(record):
        if env_.topic == topics.VIRTUAL_MAP and vmap is None:
            vmap = env_.decode()
        elif env_.topic == topics.CANDIDATES:
            c = env_.decode()
            first = first or (c, env_.stamp_ns)
            if shown is None and c.candidates and c.candidates[c.chosen].kind == "pr":
                shown = (c, env_.stamp_ns)
    png = record.with_suffix(".png")
    cands, stamp = shown or first or (None, None)
    cfg = recorded_config(record)
    prior = 4 * float(np.log(cfg.mapper.prior_sigma_m)) if cfg else None  # log det(s0^2 I)
    return plot_mission(vmap, load_world(env), trace, cands, title, png,
                        replan_stamp_ns=stamp, prior_logdet=prior)


@app.command(rich_help_panel="Recordings")
def plot(
    file: Annotated[Path, typer.Argument(help="an MCAP recording of a drive, an exploration or "
                                         "a mission")],
    out_png: Annotated[Path | None, typer.Option("--out", help="PNG to write"
                                                 + _dflt("FILE.plot.png, beside FILE (never "
                                                         "the mission's own FILE.png)"))] = None,
    allow_truncated: Annotated[bool, typer.Option(help="draw the readable part of a file "
                                                  "cut short")] = False,
    force: ForceOpt = False,
) -> None:
    """Draw a recording: structures, sonar coverage, the true path, the dead-reckoning path
    (DVL + IMU), and the SLAM estimate with its loop closures when present."""
    from vmnav.cli.paths import Output, guard_input
    from vmnav.cli.plots import plot_run
    from vmnav.shared.analysis import load_run
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.world import load_world

    inspect_recording(file, allow_truncated)  # a bad file fails here with its one-line error
    outputs = [Output(out_png or file.with_suffix(".plot.png"), out_png is not None)]
    guard_input(file, outputs)
    _claim(outputs, force)
    run = load_run(file, allow_truncated)
    if run.config is None or len(run.truth.xy) == 0:
        raise RecordingError(f"{file}: no vmnav config or no sim/truth in it: nothing to draw")
    png = plot_run(run, load_world(run.config.mission.world), outputs[0].path,
                   _loop_closures(file, allow_truncated))
    console.print(f"wrote {png}")


def _loop_closures(file: Path, allow_truncated: bool):  # type: ignore[no-untyped-def]
    """The last slam/graph's keyframe positions and its loop factors' key pairs, if any."""
    from vmnav.shared import topics
    from vmnav.shared.recording import iter_envelopes

    last = None
    for env in iter_envelopes(file, allow_truncated):
        if env.topic == topics.SLAM_GRAPH:
            last = env
    return last.decode() if last is not None else None


@app.command(rich_help_panel="Run")
def service(
    name: Annotated[str, typer.Argument(help="the service to run, e.g. recorder")],
    namespace: Annotated[str, typer.Option(help="the run id to join")] = "default",
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file"
                                                      + _dflt("none"))] = None,
    connect: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to "
                                                      "(repeatable)" + _dflt("none: the "
                                                      "--zenoh-config file's endpoints"))]
    = None,
    manifest_timeout: Annotated[float, typer.Option(help="seconds to wait for the run")] = 60.0,
) -> None:
    """Run one service as its own process, joining run NAMESPACE over Zenoh (the launcher of a
    Zenoh run starts these itself)."""
    from vmnav.shared.wiring import spec
    from vmnav.shared.zenoh_service import serve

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
        _print_json(info.to_json())
        return
    head = f"{file}: {info.messages} messages over {info.duration_s:.2f} s simulated"
    out.print(head + (" [red](truncated)[/]" if info.truncated else ""))
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
    for head, justify in (("topic", "left"), ("from", "left"), ("schema", "left"),
                          ("encoding", "left"), ("count", "right"), ("Hz", "right")):
        table.add_column(head, justify=justify, overflow="fold")  # wrap a long name, never cut it
    for c in info.channels:
        table.add_row(c.topic, c.publisher, c.schema_name, c.message_encoding, str(c.count),
                      f"{c.rate_hz:.2f}")
    out.print(table)
    for name, data in info.metadata.items():
        out.print(f"[bold]{name}[/]", highlight=False)
        if len(data) > 6 and all(len(v) < 40 for v in data.values()):  # versions: one paragraph
            out.print("  " + ", ".join(f"{k} {v}" for k, v in data.items()), highlight=False,
                      markup=False)
            continue
        for k, v in data.items():
            if len(v) > 300:
                v = f"{v[:60]}... ({len(v)} characters; vmnav inspect --json shows it all)"
            out.print(f"  {k}: {v}", highlight=False, markup=False)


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
    namespace: Annotated[str | None, typer.Option(help="run id to publish under"
                                                  + _dflt("the recording's run id"))] = None,
    connect: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to"
                                                      + _dflt(f"{DEFAULT_ENDPOINT}, unless "
                                                              "--zenoh-config"))] = None,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file"
                                                      + _dflt("none"))] = None,
    wait: Annotated[float, typer.Option(help="seconds to wait for a subscriber")] = 10.0,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Republish a recording on Zenoh in stamp order."""
    from rich.progress import Progress

    from vmnav.cli.live import replay_watched
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.replay import recorded_namespace
    from vmnav.shared.replay import replay as do_replay

    info = inspect_recording(file)  # a bad file fails here, before any network work
    ns = namespace or recorded_namespace(file)
    connect = connect or ([] if zenoh_config else [DEFAULT_ENDPOINT])
    with replay_watched(file, ns, ["tcp/127.0.0.1:0"]) as listen:
        session = _zenoh_session("peer", listen, connect, zenoh_config)
        try:
            with Progress(console=console, transient=True) as bar:
                task = bar.add_task(f"replay {file.name}", total=info.messages)
                n = do_replay(file, session, ns, None if fast else speed, wait,
                              lambda i, total: bar.update(task, completed=i))
        finally:
            session.close()
    console.print(f"replayed {n} messages under vmnav/{ns}/")


@app.command(rich_help_panel="Recordings")
def recover(
    file: FileArg,
    out_file: Annotated[Path | None, typer.Option("--out", help="the finished MCAP to write"
                                                  + _dflt("FILE-recovered.mcap"))] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
    force: ForceOpt = False,
) -> None:
    """Rewrite a recording cut short (a recorder killed mid-run) into a finished, indexed MCAP
    with everything up to its last complete record, and say how much was kept."""
    from vmnav.cli.live import recover_command
    from vmnav.cli.paths import Output
    from vmnav.shared.recording import check_readable

    check_readable(file)  # a missing or non-MCAP input fails before anything is announced
    out = out_file or file.with_name(file.stem + "-recovered.mcap")
    if out.resolve() == file.resolve():
        raise typer.BadParameter("the recovered file must not replace its input",
                                 param_hint="--out")
    _claim([Output(out, out_file is not None, "--out")], force)
    recover_command(file, out, json_out, console)


@app.command(rich_help_panel="Recordings")
def record(
    namespace: Annotated[str, typer.Option(help="run id to record")],
    out_file: Annotated[Path, typer.Option("--out", "--record", help="MCAP file to write "
                                           "(replaced if it exists)")],
    listen: Annotated[list[str] | None, typer.Option(help="endpoint to listen on as a router"
                                                     + _dflt(DEFAULT_ENDPOINT))] = None,
    connect: Annotated[list[str] | None, typer.Option(help="endpoint to connect to instead, as "
                                                      "a peer" + _dflt("none: listen"))]
    = None,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file"
                                                      + _dflt("none"))] = None,
    idle_timeout: Annotated[float | None, typer.Option(help="stop after this many seconds "
                                                       "without a message"
                                                       + _dflt("none: wait for the end of "
                                                               "the stream or Ctrl-C"))] = None,
) -> None:
    """Record everything published under a namespace (a replay, a run you did not launch) until
    the stream ends or Ctrl-C."""
    import signal
    import threading

    from vmnav.cli.paths import Output
    from vmnav.shared.replay import record_namespace

    _claim([Output(out_file, True)], False)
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
        _print_json(results)


@bench_app.command("mission")
def bench_mission(
    world: Annotated[str, typer.Option(callback=_check_world, help="the world of the mission")]
    = "marina",
    goal: Annotated[int, typer.Option(min=1, max=3, help="the world's goal 1, 2 or 3")] = 1,
    prior: Annotated[Path | None, typer.Option(help="the prior exploration"
                                               + _dflt("explore-WORLD-0.mcap in recordings/, "
                                                       "explored first when missing"))] = None,
    runners: Annotated[list[str] | None, typer.Option("--runner", help="zenoh and/or inproc"
                                                      + _dflt("both"))] = None,
    repeats: Annotated[int, typer.Option(min=1, help="repeated missions per runner")] = 3,
    max_sim_time: MaxSimOpt = 1800.0,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """A whole mission per run: start-up (launch to first tick), real-time factor of the ticks
    after it, and peak resident memory of all its processes together, under each runner."""
    from vmnav.cli.bench import prior_of
    from vmnav.cli.bench_mission import bench_mission as run_bench
    from vmnav.shared.runs import RUNNERS

    for r in runners or []:
        if r not in RUNNERS:
            raise typer.BadParameter(f"choose from {', '.join(RUNNERS)}", param_hint="--runner")
    results = run_bench(world, goal, prior or prior_of(world, console), runners or
                        ["zenoh", "inproc"], repeats, max_sim_time, console)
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
        _print_json(results)


@bench_app.command("mapper")
def bench_mapper(
    worlds: Annotated[list[str] | None, typer.Option("--world", help="worlds whose "
                                                     "exploration priors to build from"
                                                     + _dflt("marina, fish-farm, "
                                                             "bridge-tunnel"))] = None,
    repeats: Annotated[int, typer.Option(min=1, help="repeated builds")] = 5,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Virtual-map build time for the environments' priors (explored first when missing) and a
    synthetic 1000-keyframe prior over 300 x 200 m."""
    from vmnav.cli.bench import bench_mapper as run_bench

    for w in worlds or []:
        _check_world(w)
    worlds = worlds if worlds is not None else ["marina", "fish-farm", "bridge-tunnel"]
    _claim_priors(worlds)
    results = run_bench(worlds, repeats, console)
    if json_out:
        _print_json(results)


@bench_app.command("planner")
def bench_planner(
    worlds: Annotated[list[str] | None, typer.Option("--world", help="worlds to plan in"
                                                     + _dflt("marina, fish-farm, "
                                                             "bridge-tunnel"))] = None,
    positions: Annotated[int, typer.Option(min=1, help="replan positions along each "
                                           "exploration route (each to all three goals)")] = 20,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Per replan: utility evaluation time of all candidates (the paper's Table I measure) and
    A* time, VM and SD, on each world's prior (explored first when missing)."""
    from vmnav.cli.bench import bench_planner as run_bench

    for w in worlds or []:
        _check_world(w)
    worlds = worlds or ["marina", "fish-farm", "bridge-tunnel"]
    _claim_priors(worlds)
    results = run_bench(worlds, positions, console)
    if json_out:
        _print_json(results)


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

    _claim_priors([world])
    results = run_bench(world, laps, console)
    if json_out:
        _print_json(results)


def _short_helps(typer_app: typer.Typer) -> None:
    """The command lists of `vmnav --help` show each command's first docstring paragraph as one
    flowing line (the rich help keeps a docstring's hard line breaks there, and breaks them
    mid-sentence)."""
    import inspect as pyinspect

    for info in typer_app.registered_commands:
        doc = pyinspect.getdoc(info.callback) if info.callback else None
        if info.short_help is None and info.help is None and doc:
            info.short_help = " ".join(doc.split("\n\n")[0].split())
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _short_helps(group.typer_instance)


def main() -> None:
    _short_helps(app)
    from vmnav.cli.live import expand_foxglove_flag

    sys.argv = expand_foxglove_flag(sys.argv)
    try:
        app()
    except VmnavError as exc:
        console.print(f"[red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
