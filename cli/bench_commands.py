"""The `vmnav bench` commands: parsing and printing; the benchmarks are cli/bench.py's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from vmnav.cli.common import MaxSimOpt, check_world, claim_priors, console, dflt, print_json

bench_app = typer.Typer(help="Benchmarks: medians over repeated runs.", no_args_is_help=True)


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
        print_json(results)


@bench_app.command("mission")
def bench_mission(
    world: Annotated[str, typer.Option(callback=check_world, help="the world of the mission")]
    = "marina",
    goal: Annotated[int, typer.Option(min=1, max=3, help="the world's goal 1, 2 or 3")] = 1,
    prior: Annotated[Path | None, typer.Option(help="the prior exploration"
                                               + dflt("explore-WORLD-0.mcap in recordings/, "
                                                       "explored first when missing"))] = None,
    runners: Annotated[list[str] | None, typer.Option("--runner", help="zenoh and/or inproc"
                                                      + dflt("both"))] = None,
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
    world: Annotated[str, typer.Option(callback=check_world, help="world to simulate")]
    = "marina",
    sim_seconds: Annotated[float, typer.Option(min=1.0, help="simulated seconds per run")] = 120.0,
    repeats: Annotated[int, typer.Option(min=1, help="repeated runs")] = 5,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Simulator speed on one core: real-time factor, vehicle steps/s, sonar images/s."""
    from vmnav.cli.bench import bench_sim as run_bench

    results = run_bench(world, sim_seconds, repeats, console)
    if json_out:
        print_json(results)


@bench_app.command("mapper")
def bench_mapper(
    worlds: Annotated[list[str] | None, typer.Option("--world", help="worlds whose "
                                                     "exploration priors to build from"
                                                     + dflt("marina, fish-farm, "
                                                             "bridge-tunnel"))] = None,
    repeats: Annotated[int, typer.Option(min=1, help="repeated builds")] = 5,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Virtual-map build time for the environments' priors (explored first when missing) and a
    synthetic 1000-keyframe prior over 300 x 200 m."""
    from vmnav.cli.bench import bench_mapper as run_bench

    worlds = _bench_worlds(worlds)
    results = run_bench(worlds, repeats, console)
    if json_out:
        print_json(results)


@bench_app.command("planner")
def bench_planner(
    worlds: Annotated[list[str] | None, typer.Option("--world", help="worlds to plan in"
                                                     + dflt("marina, fish-farm, "
                                                             "bridge-tunnel"))] = None,
    positions: Annotated[int, typer.Option(min=1, help="replan positions along each "
                                           "exploration route (each to all three goals)")] = 20,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Per replan: utility evaluation time of all candidates (the paper's Table I measure) and
    A* time, VM and SD, on each world's prior (explored first when missing)."""
    from vmnav.cli.bench import bench_planner as run_bench

    worlds = _bench_worlds(worlds)
    results = run_bench(worlds, positions, console)
    if json_out:
        print_json(results)


@bench_app.command("slam")
def bench_slam(
    world: Annotated[str, typer.Option(callback=check_world, help="whose exploration to "
                                       "replay (explored first when missing)")] = "marina",
    laps: Annotated[int, typer.Option(min=1, help="times the sensor stream is fed")] = 3,
    config: Annotated[Path | None, typer.Option(
        help="TOML or JSON file whose values replace the exploration's recorded config (say "
        "[slam] ahrs_bias_factors = true)" + dflt("none: the recorded config"))] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """SLAM time per keyframe on one core, median and p99 around 100, 500 and 1000 keyframes:
    the keyframe update (registration, iSAM2, marginals, PCM), each loop-verification stage
    (one per tick between keyframes), their sum per keyframe, and the map update."""
    from vmnav.cli.bench import bench_slam as run_bench

    if config is not None:  # a bad file is an error before anything is explored
        from vmnav.shared.config import load_config, with_file

        with_file(load_config(), config)
    claim_priors([world])
    results = run_bench(world, laps, console, config)
    if json_out:
        print_json(results)


def _bench_worlds(worlds: list[str] | None) -> list[str]:
    """The worlds a bench runs on (checked; the built-in three by default), their priors claimed."""
    for w in worlds or []:
        check_world(w)
    worlds = worlds or ["marina", "fish-farm", "bridge-tunnel"]
    claim_priors(worlds)
    return worlds
