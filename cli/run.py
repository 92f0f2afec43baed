"""The run commands: demo, drive, explore, mission, and one service of a Zenoh run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from vmnav.cli.common import (
    ConfigOpt,
    EnvArg,
    ExternalOpt,
    ForceOpt,
    JsonSummaryOpt,
    MaxSimOpt,
    PlannerOpt,
    RunIdOpt,
    RunnerOpt,
    SeedOpt,
    SpawnOpt,
    SwapOpt,
    ZenohConfigOpt,
    claim_outputs,
    console,
    dflt,
    ending,
    exploration_path,
    print_json,
    record_opt,
    run_with_progress,
)
from vmnav.cli.live import FoxgloveOpt


@dataclass
class RunCommand:
    """What every run command does around its run: the config from the file and the flags, the
    recording's path (checked before the work starts), and the launch with a progress bar, with
    the swapped and the external services applied to the config it launches."""

    runner: str
    seed: int
    config: Path | None
    run_id: str | None = None
    zenoh_config: Path | None = None
    spawn: bool = True
    swaps: list[str] | None = None
    external: list[str] | None = None

    def __post_init__(self) -> None:
        """What can be checked before any work (an exploration first, say): the syntax and
        the names of the swaps and external services, and that each factory imports."""
        from vmnav.shared.errors import ConfigError
        from vmnav.shared.plugins import SERVICES_GROUP, load
        from vmnav.shared.swaps import check_names, parse_swap
        from vmnav.shared.wiring import SERVICES

        self.swapped = dict(parse_swap(s) for s in self.swaps or [])
        check_names(self.swapped, tuple(SERVICES), "--swap")
        for name, ref in self.swapped.items():
            load(ref, SERVICES_GROUP, f"--swap {name}")
        check_names(self.external or [], tuple(SERVICES), "--external")
        if self.external and self.runner != "zenoh":
            raise ConfigError("--external: only a Zenoh run can wait for a service started "
                              "elsewhere; use --runner zenoh")

    def load(self, max_sim_time: float, **sections: dict[str, Any]) -> Any:
        """The run's config: the file, then the flags (`sections`: the command's own)."""
        from vmnav.shared.config import load_config

        zenoh = {"config_file": self.zenoh_config} if self.zenoh_config else {}
        return load_config(self.config, run={"seed": self.seed, "max_sim_time_s": max_sim_time},
                           zenoh=zenoh, **sections)

    def recording(self, record: Path | None, default: str, force: bool) -> Path:
        """The recording to write: `record`, else `default` in recordings/; claimed unless the
        services run elsewhere (--attach: the recorder writes there)."""
        from vmnav.cli.paths import Output

        path = record or Path("recordings") / default
        if self.spawn:
            claim_outputs([Output(path, record is not None, "--record")], force)
        return path

    def _apply(self, services: tuple[str, ...], cfg: Any) -> Any:
        """`cfg` with the swaps and the external services of the command line."""
        from vmnav.shared.swaps import check_names

        check_names(self.swapped, services, "--swap")
        check_names(self.external or [], services, "--external")
        over: dict[str, Any] = {"services": self.swapped} if self.swapped else {}
        if self.external:
            over["zenoh"] = {"external": tuple(self.external)}
        return cfg.with_overrides(**over) if over else cfg

    def check(self, services: tuple[str, ...], cfg: Any) -> None:
        """Check the swaps as the run will (each swapped service built once), before its files
        are announced: an error is then the only line."""
        from vmnav.shared.swaps import check_swaps
        from vmnav.shared.wiring import RunContext

        if "planner" in services and cfg.planner.strategy == "em":
            from vmnav.services.planner.service import em_params

            em_params(cfg)  # its parameters from the SLAM's: a combination it refuses says so
        check_swaps(RunContext("check", self._apply(services, cfg), services))

    def launch(self, graph_name: str, services: tuple[str, ...], cfg: Any, runner: str,
               record: Path, run_id: str | None = None, spawn: bool = True,
               command: str | None = None) -> Any:
        """A launcher (shared/missions.py's `Launcher`) that runs with the swaps and the
        external services of the command line."""
        return run_with_progress(graph_name, services, self._apply(services, cfg), runner,
                                 record, run_id, spawn, command)

    def run(self, graph_name: str, services: tuple[str, ...], cfg: Any, record: Path) -> Any:
        """The run's result, or None when it ran attached (said so here)."""
        result = self.launch(graph_name, services, cfg, self.runner, record, self.run_id,
                             self.spawn)
        if not self.spawn:
            console.print(f"run {self.run_id or graph_name} finished; the recorder wrote {record}")
            return None
        return result


def demo(
    runner: RunnerOpt = "zenoh",
    seed: SeedOpt = 0,
    record: Annotated[Path | None, record_opt("demo-SEED.mcap in recordings/")] = None,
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
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.recording import payload_digest
    from vmnav.shared.wiring import graph

    cmd = RunCommand(runner, seed, config, run_id, zenoh_config, spawn)
    cfg = cmd.load(max_sim_time)
    record = cmd.recording(record, f"demo-{seed}.mcap", force)
    result = cmd.run("toy", graph("toy"), cfg, record)
    if result is None:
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
        print_json(summary)


def _check_route(value: str) -> str:
    from vmnav.shared.config import ROUTES

    routes = [r for r in ROUTES if r != "planner"]  # the planner's route is vmnav mission's
    if value not in routes:
        raise typer.BadParameter(f"use {', '.join(routes[:-1])} or {routes[-1]}")
    return value


def drive(
    env: EnvArg,
    route: Annotated[str, typer.Option(callback=_check_route,
                                       help="explore: the world's exploration route; goal1, "
                                       "goal2, goal3: a straight line from the start")]
    = "explore",
    pose_source: Annotated[str, typer.Option(help="truth: guidance on sim/truth, no SLAM; slam: "
                                             "guidance on slam/pose with SLAM in the loop")]
    = "truth",
    runner: RunnerOpt = "zenoh",
    seed: SeedOpt = 0,
    record: Annotated[Path | None, record_opt("drive-ENV-SEED.mcap in recordings/")] = None,
    max_sim_time: MaxSimOpt = 3600.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
    force: ForceOpt = False,
    foxglove: FoxgloveOpt = None,
    swap: SwapOpt = None,
    external: ExternalOpt = None,
) -> None:
    """Drive a route of ENV in closed loop (sim + guidance/control) and record it; report the
    cross-track error and how far plain dead reckoning (DVL + IMU) drifts from the truth."""
    import numpy as np

    from vmnav.services.control.service import route_of
    from vmnav.shared.analysis import (
        cross_track_errors,
        dead_reckoning_error,
        error_at_distance,
        load_run,
    )
    from vmnav.shared.wiring import graph
    from vmnav.shared.world import load_world

    if pose_source not in ("truth", "slam"):
        raise typer.BadParameter("use truth or slam", param_hint="--pose-source")
    cmd = RunCommand(runner, seed, config, run_id, zenoh_config, spawn, swap, external)
    source = "slam/pose" if pose_source == "slam" else "sim/truth"
    cfg = cmd.load(max_sim_time, mission={"world": env, "route": route},
                   control={"pose_source": source})
    name = Path(env).stem
    services = graph("explore" if pose_source == "slam" else "drive")
    cmd.check(services, cfg)
    record = cmd.recording(record, f"drive-{name}-{seed}.mcap", force)
    result = cmd.run("drive", services, cfg, record)
    if result is None:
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
    state = ending(summary["state"], result.stop_reason)
    console.print(
        f"[bold]{state}[/]{' ' + summary['reason'] if summary['reason'] else ''} after "
        f"{summary['sim_time_s']:.0f} s simulated, {summary['distance_m']:.0f} m; cross-track mean "
        f"{summary['cross_track_mean_m']:.2f} m, max {summary['cross_track_max_m']:.2f} m; "
        f"dead reckoning {drift}; recorded to {record}")
    if json_out:
        print_json(summary)


def _explore(env: str, seed: int, out_file: Path, cmd: RunCommand,
             max_sim_time: float) -> dict:  # type: ignore[type-arg]
    """Run the exploration of ENV and report its SLAM against the recorded truth."""
    from vmnav.shared.missions import run_exploration

    # the command that makes this exploration by itself (a mission may be running it first)
    command = (f"vmnav explore {env} --seed {seed} --record {out_file} --runner {cmd.runner} "
               f"--max-sim-time {max_sim_time:g}"
               + (f" --config {cmd.config}" if cmd.config else "")
               + "".join(f" --swap {s}" for s in cmd.swaps or [])
               + "".join(f" --external {s}" for s in cmd.external or []))
    summary, report = run_exploration(env, seed, out_file, cmd.runner, max_sim_time, cmd.config,
                                      cmd.launch, command)
    state = ending(summary["state"], summary["stop_reason"])
    worst = (f"worst accepted loop {report.worst_loop_error_m:.2f} m off the truth"
             if report.loops_accepted else "no loop accepted")
    console.print(
        f"[bold]{state}[/] after {summary['sim_time_s']:.0f} s simulated, "
        f"{report.distance_m:.0f} m; {report.keyframes} keyframes, {report.icp_factors} ICP "
        f"factors, loop closures {report.loops_accepted} accepted / {report.loops_rejected} "
        f"rejected; position RMSE: SLAM {report.slam_rmse_m:.2f} m online, "
        f"{report.graph_rmse_m:.2f} m in the final graph, dead reckoning "
        f"{report.dead_reckoning_rmse_m:.2f} m; after the best rigid fit to the truth (ATE): "
        f"graph {report.graph_ate_m:.2f} m, dead reckoning {report.dead_reckoning_ate_m:.2f} m; "
        f"the first keyframe's heading {report.anchor_heading_error_deg:+.2f} deg off, which "
        f"alone turns the map {report.anchor_floor_m:.2f} m (RMSE) about the start; {worst}; "
        f"mean NEES {report.mean_nees:.2f} (2-DOF); recorded to {out_file}")
    return summary


def explore(
    env: EnvArg,
    seed: SeedOpt = 0,
    out_file: Annotated[Path | None,
                        record_opt("explore-ENV-SEED.mcap in recordings/, the prior a "
                                   "mission looks for")] = None,
    runner: RunnerOpt = "zenoh",
    max_sim_time: MaxSimOpt = 3600.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    force: ForceOpt = False,
    foxglove: FoxgloveOpt = None,
    swap: SwapOpt = None,
    external: ExternalOpt = None,
) -> None:
    """The prior exploration: drive ENV's exploration route with sonar SLAM in the loop, record
    it, and report SLAM against the recorded truth. Guidance steers on the truth, as the paper's
    teleoperated explorations did (SLAM sees only the sensors; `mission.explore_steer_on = "slam"`
    steers on its estimate). The marina's route is 2.3 km, about 38 minutes simulated."""
    from vmnav.shared.missions import explore_config
    from vmnav.shared.wiring import graph

    cmd = RunCommand(runner, seed, config, swaps=swap, external=external)
    cmd.check(graph("explore"), explore_config(env, seed, max_sim_time, config))
    path = cmd.recording(out_file, exploration_path(env, seed).name, force)
    summary = _explore(env, seed, path, cmd, max_sim_time)
    if json_out:
        print_json(summary)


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


def mission(
    env: EnvArg,
    goal: Annotated[int, typer.Option(min=1, max=3, help="the world's goal 1, 2 or 3")] = 1,
    planner: PlannerOpt = "vm",
    seed: SeedOpt = 0,
    prior: Annotated[Path | None, typer.Option(
        help="the prior exploration recording"
        + dflt("explore-ENV-SEED.mcap in recordings/; when it is missing, a full "
               "exploration (vmnav explore) runs first: 2.3 km, about 38 min simulated, "
               "minutes of wall time"))]
    = None,
    runner: RunnerOpt = "zenoh",
    record: Annotated[Path | None,
                      record_opt("mission-ENV-GOAL-PLANNER-SEED.mcap in recordings/, and "
                                 "its PNG beside it")] = None,
    max_sim_time: MaxSimOpt = 1800.0,
    config: ConfigOpt = None,
    json_out: JsonSummaryOpt = False,
    run_id: RunIdOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    spawn: SpawnOpt = True,
    force: ForceOpt = False,
    foxglove: FoxgloveOpt = None,
    swap: SwapOpt = None,
    external: ExternalOpt = None,
) -> None:
    """Plan and drive to a goal of ENV under uncertainty, starting SLAM and the virtual map from
    a prior exploration; record it, draw it (PNG beside the recording) and report it.

    Exits 0 when the goal is reached, 1 when the mission failed or ran out of time."""
    from vmnav.cli.paths import Output
    from vmnav.shared.missions import mission_config, run_mission
    from vmnav.shared.prior import load_prior
    from vmnav.shared.wiring import graph

    cmd = RunCommand(runner, seed, config, run_id, zenoh_config, spawn, swap, external)
    _check_goal_in_world(env, goal)
    name = Path(env).stem
    named = record is not None
    record = record or Path("recordings") / f"mission-{name}-{goal}-{planner}-{seed}.mcap"
    outputs = [Output(record, named, "--record"), Output(record.with_suffix(".png"), named,
                                                         "--record")] if spawn else []
    explore_first = prior is None and not exploration_path(env, seed).exists()
    if explore_first:  # checked before the exploration; else once the prior is known good
        claim_outputs([Output(exploration_path(env, seed), False, "--prior"), *outputs], force)
    if prior is None:
        prior = exploration_path(env, seed)
        if not prior.exists():
            console.print(f"no exploration of {name} with seed {seed} yet: exploring first "
                          f"({prior}; --prior F starts from another one)")
            # the prior a later mission reuses: explored with the built-in services
            _explore(env, seed, prior, RunCommand(runner, seed, config), 3600.0)
    with console.status(f"reading the prior {prior}"):
        loaded = load_prior(prior)
    if loaded.world is not None and Path(loaded.world).stem != name:
        raise typer.BadParameter(f"{prior} explored {Path(loaded.world).stem}, not {name}",
                                 param_hint="--prior")
    if not explore_first:
        cmd.check(graph("mission"), mission_config(env, goal, planner, seed, prior, max_sim_time,
                                                   config, zenoh_config))
        claim_outputs(outputs, force)
    title = f"{name}, goal {goal}, {planner} planner, seed {seed}"
    outcome = run_mission(env, goal, planner, seed, prior, runner, record, max_sim_time, config,
                          zenoh_config, run_id, spawn, cmd.launch,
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
        print_json(summary)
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


def service(
    name: Annotated[str, typer.Argument(help="the service to run, e.g. recorder")],
    namespace: Annotated[str, typer.Option(help="the run id to join")] = "default",
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file"
                                                      + dflt("none"))] = None,
    connect: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to "
                                                      "(repeatable)" + dflt("none: the "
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
