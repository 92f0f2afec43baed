"""What the command groups share: the consoles, the options every run command takes, and the
checks and launch-with-progress they use."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from vmnav.shared.errors import VmnavError

console = Console(stderr=True)
out = Console()

RUNNER_HELP = "zenoh: one process per service over Zenoh; inproc: all in this process"


def dflt(text: str) -> str:
    """A default the help cannot show by itself (None standing for a derived path, say), written
    so that the rich help renderer prints it instead of eating the brackets as markup."""
    return f" \\[default: {text}]"


def print_json(data: object) -> None:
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


def claim_outputs(outputs: list, force: bool) -> None:  # type: ignore[type-arg]
    """Check the files a command will write before its work starts, and say where they go."""
    from vmnav.cli.paths import claim

    claim(outputs, force, lambda text: console.print(text, highlight=False, soft_wrap=True))


def check_runner(value: str) -> str:
    from vmnav.shared.runs import RUNNERS

    if value not in RUNNERS:
        raise typer.BadParameter(f"choose one of {', '.join(RUNNERS)}")
    return value


def check_speed(value: float) -> float:
    if value <= 0:
        raise typer.BadParameter("must be > 0 (use --fast for no pacing)")
    return value


def check_world(value: str) -> str:
    from vmnav.shared.world import load_world

    try:
        load_world(value)
    except VmnavError as exc:
        raise typer.BadParameter(str(exc)) from None
    return value


EnvArg = Annotated[str, typer.Argument(callback=check_world,
                                       help="world name (vmnav worlds) or a world .toml file")]
SeedOpt = Annotated[int, typer.Option(min=0, help="master seed")]
RunnerOpt = Annotated[str, typer.Option(callback=check_runner, help=RUNNER_HELP)]
MaxSimOpt = Annotated[float, typer.Option(min=0.1, help="simulated seconds at most")]
ConfigOpt = Annotated[Path | None, typer.Option(help="TOML or JSON config file (vmnav config "
                                               "shows what it resolves to)"
                                               + dflt("none: the built-in defaults and "
                                                       "VMNAV_* environment variables"))]
JsonSummaryOpt = Annotated[bool, typer.Option("--json", help="print a JSON summary last")]
RunIdOpt = Annotated[str | None, typer.Option(help="namespace of the run"
                                              + dflt("a new one, <graph>-<8 hex digits>"))]
ZenohConfigOpt = Annotated[Path | None, typer.Option(help="Zenoh JSON5 config: join a router "
                                                     "instead of hosting one"
                                                     + dflt("none: host a router on "
                                                             "127.0.0.1"))]
SpawnOpt = Annotated[bool, typer.Option("--spawn/--attach", help="start the service processes; "
                                        "--attach: they are started elsewhere (compose.yaml)")]
ForceOpt = Annotated[bool, typer.Option("--force", help="replace output files that exist; without "
                                        "it only files named on the command line are replaced")]


def record_opt(default: str) -> object:
    """--record, the one name of the recording a run command writes (--out: its alias)."""
    return typer.Option("--record", "--out", help="MCAP file to write (replaced if it exists)"
                        + dflt(default))


def ending(state: str, stop_reason: str) -> str:
    """How a run ended, in words: reached or failed as the supervisor says, else why it stopped
    (a run still 'running' at its time limit did not fail)."""
    if state in ("reached", "failed"):
        return state
    return {"time-limit": "stopped at the time limit",
            "interrupted": "interrupted"}.get(stop_reason, state)


def run_with_progress(graph_name, services, cfg, runner, record,  # type: ignore[no-untyped-def]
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


def exploration_path(env: str, seed: int) -> Path:
    return Path("recordings") / f"explore-{Path(env).stem}-{seed}.mcap"


def claim_priors(worlds: list[str]) -> None:
    """A benchmark explores the worlds whose seed-0 prior is missing: check where it writes."""
    from vmnav.cli.paths import Output

    claim_outputs([Output(exploration_path(w, 0), False, "--world") for w in worlds
                   if not exploration_path(w, 0).exists()], False)


def check_planner(value: str) -> str:
    from vmnav.services.planner.strategies import known_strategies

    if value not in known_strategies():
        raise typer.BadParameter(f"choose one of {', '.join(known_strategies())}")
    return value


PlannerOpt = Annotated[str, typer.Option("--planner", callback=check_planner,
                                         help="vm: virtual-map utility (the paper's); "
                                         "vm-rel: its cells counted relative to the map's best "
                                         "cell; vm-heading: a virtual map per heading (not the "
                                         "paper's); vm-heading-rel: both; vm-rel-search, "
                                         "vm-heading-rel-search: with the roadmap path of "
                                         "best utility as one more candidate; sd: shortest "
                                         "distance; "
                                         "em: belief propagation "
                                         "per candidate (the paper's EM baseline); or "
                                         "an installed strategy (vmnav services)")]


SwapOpt = Annotated[list[str] | None, typer.Option(
    "--swap", metavar="NAME=FACTORY", help="build service NAME with FACTORY: module:factory or "
    "an installed plugin's name (vmnav services); repeatable"
    + dflt("none: the config's \\[services]"))]
ExternalOpt = Annotated[list[str] | None, typer.Option(
    "--external", metavar="NAME", help="zenoh runner: start every service but NAME and wait "
    "for NAME to join, run elsewhere as vmnav service NAME; repeatable" + dflt("none"))]


FileArg = Annotated[Path, typer.Argument(help="an MCAP recording")]


def zenoh_session(mode: str, listen: list[str], connect: list[str],
                  zenoh_config: Path | None):  # type: ignore[no-untyped-def]
    from vmnav.shared.zenoh_runner import open_session, session_config

    return open_session(session_config(mode, listen, connect, zenoh_config))


DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

