"""`vmnav experiment run|report`: the paper's evaluation (many seeded missions per environment,
goal and planner) on a Dask cluster, resumable, and its figures and tables."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

experiment_app = typer.Typer(help="The paper's evaluation: a grid of seeded missions on a Dask "
                             "cluster, and its figures and Table I.", no_args_is_help=True)
console = Console(stderr=True)

OutDirArg = Annotated[Path, typer.Argument(help="the experiment's directory (its tables, priors, "
                                           "figures)")]


def _ints(text: str, what: str) -> tuple[int, ...]:
    from vmnav.shared.experiment import ExperimentError

    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ExperimentError(f"{what} {text!r}: give comma-separated integers") from None
    if not values or min(values) < 0:
        raise ExperimentError(f"{what} {text!r}: give comma-separated integers >= 0")
    return values


def _names(text: str) -> tuple[str, ...]:
    return tuple(dict.fromkeys(v.strip() for v in text.split(",") if v.strip()))


@experiment_app.command("run")
def run(
    out_dir: OutDirArg,
    envs: Annotated[str, typer.Option(help="comma-separated worlds (names or .toml files)")]
    = "marina,fish-farm,bridge-tunnel",
    goals: Annotated[str, typer.Option(help="comma-separated goals (1..3)")] = "1,2,3",
    planners: Annotated[str, typer.Option(help="comma-separated planner strategies")] = "vm,sd",
    trials: Annotated[int, typer.Option(min=1, help="seeds 0..N-1 per env, goal, planner and "
                                        "prior seed")] = 100,
    prior_seeds: Annotated[str, typer.Option(help="comma-separated exploration seeds; each is "
                                             "explored once, in a task of its own")] = "0",
    scheduler: Annotated[str | None, typer.Option(help="an existing Dask scheduler, e.g. "
                                                  "tcp://HOST:8786 \\[default: a LocalCluster]")]
    = None,
    connect_timeout: Annotated[float, typer.Option(min=0.1, help="seconds to reach --scheduler "
                                                   "and for its first worker")] = 10.0,
    workers: Annotated[int | None, typer.Option(min=1, help="LocalCluster workers, one "
                                                "thread each \\[default: one per core]")] = None,
    record: Annotated[bool, typer.Option(help="keep each trial's MCAP in OUT_DIR/recordings")]
    = False,
    max_sim_time: Annotated[float, typer.Option(min=1.0, help="simulated seconds per mission "
                                                "at most")] = 1800.0,
    explore_sim_time: Annotated[float, typer.Option(min=1.0, help="simulated seconds per "
                                                    "exploration at most")] = 3600.0,
    config: Annotated[Path | None, typer.Option(help="TOML or JSON config for every run "
                                                "\\[default: none, the built-in defaults]")]
    = None,
    explore_config: Annotated[Path | None, typer.Option(
        help="TOML or JSON file whose values replace --config's in the explorations only "
             "(say `\\[services] slam = \"vmnav.services.slam.oracle:make\"`: priors with a "
             "true-pose fix per keyframe) \\[default: none]")] = None,
    retry_errors: Annotated[bool, typer.Option(help="run again the trials whose row is an "
                                               "error (not a failed mission)")] = False,
) -> None:
    """Run every trial of the grid that OUT_DIR does not hold yet, one seeded in-process
    mission per Dask task; a second run of the same command runs only what is missing."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from vmnav.shared.experiment import (
        ExperimentError,
        Grid,
        check_planners,
        done_keys,
        make_settings,
        open_out_dir,
        save_worlds,
        world_ref,
    )
    from vmnav.shared.experiment_run import Counts, connect, run_grid

    env_list, planner_list = _names(envs), _names(planners)
    goal_list, seed_list = _ints(goals, "--goals"), _ints(prior_seeds, "--prior-seeds")
    if not env_list or not planner_list:
        raise ExperimentError("give at least one env and one planner")
    if any(g not in (1, 2, 3) for g in goal_list):
        raise ExperimentError(f"--goals {goals!r}: every world has goals 1, 2 and 3")
    check_planners(list(planner_list))
    refs = {r.name: r for r in (world_ref(e) for e in env_list)}
    if len(refs) != len(env_list):
        raise ExperimentError(f"--envs {envs!r}: two envs share a name")
    grid = Grid(env_list, goal_list, planner_list, tuple(range(trials)), seed_list)
    settings = make_settings(list(env_list), max_sim_time, explore_sim_time, config,
                             explore_config)
    open_out_dir(out_dir, settings)
    save_worlds(out_dir, list(env_list))
    todo = len(grid.trials()) - len(done_keys(out_dir, retry_errors) & {
        t.key for t in grid.trials()})
    if todo == 0:
        console.print(f"all {len(grid.trials())} trials are in {out_dir} already: nothing to run")
        return
    with console.status("starting the Dask cluster" if scheduler is None
                        else f"connecting to {scheduler}"):
        client, cluster = connect(scheduler, workers, connect_timeout)
    n_workers = len(client.scheduler_info()["workers"])
    t0 = time.perf_counter()
    stop = threading.Event()

    def on_sigint(signum: int, frame: object) -> None:
        stop.set()
        raise KeyboardInterrupt

    # a run started with Ctrl-C ignored (a background job of a script) keeps ignoring it
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, on_sigint)
    try:
        with Progress(TextColumn("[bold]trials"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("{task.fields[counts]}"), TimeElapsedColumn(),
                      TextColumn("ETA"), TimeRemainingColumn(), console=console) as bar:
            task = bar.add_task("trials", total=todo, counts="")

            def on_event(kind: str, counts: Counts, row: dict | None) -> None:  # type: ignore[type-arg]
                if kind == "prior" and row is not None:
                    bar.console.print(
                        f"prior {row['env']} seed {row['seed']}: {row['state']} after "
                        f"{row['sim_time_s']:.0f} s simulated, {row['keyframes']} keyframes, "
                        f"{row['loops_accepted']} loops, SLAM RMSE {row['slam_rmse_m']:.2f} m "
                        f"({row['wall_s']:.0f} s wall on {row['worker_host']})",
                        soft_wrap=not bar.console.is_terminal)
                if kind == "trial" and row is not None and row["state"] == "error":
                    bar.console.print(f"[red]{row['key']}[/]: {row['reason']}")
                elif kind == "trial" and row is not None and not bar.console.is_terminal:
                    # no live bar in a log file: a line per trial, so that a background
                    # run's log says how far it is
                    bar.console.print(_trial_line(row, counts.done, todo,
                                                  time.perf_counter() - t0),
                                      soft_wrap=True, markup=False, highlight=False)
                bar.update(task, completed=counts.done,
                           counts=f"{counts.done - counts.failed} reached, "
                           f"{counts.failed} failed ({counts.errors} errors)")

            counts = run_grid(client, out_dir, grid, settings, refs, record, retry_errors,
                              on_event, stop)
    finally:
        signal.signal(signal.SIGINT, previous)
        client.close()
        if cluster is not None:
            cluster.close()
    if stop.is_set():  # a library may have caught the KeyboardInterrupt: Ctrl-C still ends it
        raise KeyboardInterrupt
    wall = time.perf_counter() - t0
    rate = counts.done / wall * 3600 if wall > 0 else float("nan")
    console.print(
        f"{counts.done} trials run ({counts.failed} did not reach the goal, {counts.errors} "
        f"errors), {counts.skipped} already in {out_dir}; {wall:.0f} s on {n_workers} "
        f"worker{'s' if n_workers != 1 else ''}: "
        f"{rate:.0f} trials/hour")
    print(json.dumps({"out_dir": str(out_dir), "trials": counts.total, "run": counts.done,
                      "failed": counts.failed, "errors": counts.errors,
                      "skipped": counts.skipped, "workers": n_workers,
                      "wall_s": round(wall, 2), "trials_per_hour": round(rate, 1)}))


def _trial_line(row: dict, done: int, todo: int, wall_s: float) -> str:  # type: ignore[type-arg]
    """One finished trial for a log: where the run is, what the trial gave, the time left."""
    eta = wall_s / done * (todo - done) if done else float("nan")
    what = (f"reached, {row['distance_m']:.0f} m, mean U {row['uncertainty_mean']:.3f} m"
            if row["reached"] else f"{row['state']}: {row.get('reason') or 'no reason given'}")
    return (f"trial {done}/{todo} {row['key']}: {what} ({row.get('wall_s', 0.0):.0f} s wall; "
            f"{wall_s / 60:.0f} min elapsed, about {eta / 60:.0f} min left)")


@experiment_app.command("report")
def report(
    out_dir: OutDirArg,
    out: Annotated[Path | None, typer.Option("--out", help="where the figures and tables go "
                                             "\\[default: OUT_DIR/report]")] = None,
) -> None:
    """Draw an experiment from its tables alone: uncertainty and position error against
    distance per env and goal, the virtual maps with start and goals (PNG and SVG), Table I
    and the VM / SD (and VM / EM) summary with confidence intervals (Markdown and CSV)."""
    from vmnav.cli.experiment_report import write_report

    for path in write_report(out_dir, out or out_dir / "report", console):
        print(path)
