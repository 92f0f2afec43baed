"""`vmnav rerun`, `vmnav replan` and `vmnav vmap`: one service, or the virtual map, made again
offline from a recording, and compared with what the run recorded. Parsing and printing only:
the work is in shared/offline.py and shared/analysis.py."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

if TYPE_CHECKING:
    from vmnav.shared.offline import Factory, RerunReport
    from vmnav.shared.wiring import RunContext

rerun_app = typer.Typer()
console = Console(stderr=True)
out = Console()


def _dflt(text: str) -> str:
    return f" \\[default: {text}]"  # escaped: the rich help would eat the brackets as markup


JsonOpt = Annotated[bool, typer.Option("--json", help="print a JSON summary last")]
ForceOpt = Annotated[bool, typer.Option("--force", help="replace output files that exist; without "
                                        "it only files named on the command line are replaced")]


def _claim_one(source: Path, out_file: Path | None, default: Path, force: bool) -> Path:
    """The recording a command writes: checked before the work starts, never over its input
    (announced by `_start`, once the service is built)."""
    from vmnav.cli.paths import Output, claim, guard_input

    outputs = [Output(out_file or default, out_file is not None)]
    guard_input(source, outputs)
    return claim(outputs, force)[0]


def _start(file: Path, service: str, ctx: RunContext, out_file: Path,
           meta: dict[str, dict[str, str]], factory: Factory | None = None,
           keep: tuple[str, ...] = ()) -> RerunReport:
    """Build the service (a failure is one error line), say where its outputs go, and re-run it
    with a progress bar."""
    from rich.progress import Progress

    from vmnav.shared.offline import Rerun, rerun_to_recording

    run = Rerun(file, service, ctx, factory)
    console.print(f"will write {out_file.resolve()}", highlight=False, soft_wrap=True)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"re-running {service}", total=None)

        def on_tick(k: int, n: int) -> None:
            if k % 100 == 0:
                bar.update(task, completed=k, total=n)

        return rerun_to_recording(run, out_file, meta, keep, on_tick)


def _swapped_factory(service: str, swaps: list[str]) -> tuple[str | None, Factory | None]:
    """The one --swap `vmnav rerun` takes: a factory for the service it re-runs."""
    from vmnav.shared.errors import ConfigError
    from vmnav.shared.offline import load_factory, parse_swap

    pairs = [parse_swap(s) for s in swaps]
    others = [name for name, _ in pairs if name != service]
    if others:
        raise ConfigError(f"--swap {others[0]}=...: vmnav rerun re-runs {service} alone, so "
                          f"only {service} can be swapped")
    if len(pairs) > 1:
        raise ConfigError(f"--swap {service} is given {len(pairs)} times; give it once")
    if not pairs:
        return None, None
    return pairs[0][1], load_factory(pairs[0][1])


QUALITY = (("loops_accepted", "loops accepted", "{:.0f}"),
           ("graph_rmse_m", "graph RMSE (m)", "{:.2f}"),
           ("dead_reckoning_rmse_m", "dead reckoning RMSE (m)", "{:.2f}"),
           ("graph_ate_m", "graph ATE (m)", "{:.2f}"),
           ("worst_loop_error_m", "worst loop (m)", "{:.2f}"),
           ("mean_nees", "NEES, graph", "{:.2f}"),
           ("online_nees", "NEES, online", "{:.2f}"))


def _slam_quality(file: Path, out_file: Path) -> dict[str, Any] | None:
    """SLAM's figures against the truth (`slam_report`), the recorded run's and the re-run's
    (which reads the truth from its source), for a run without a prior (an exploration: a
    mission's graph holds the prior's keyframes, on another run's clock). None for a mission,
    or when the recording holds no truth or no SLAM run to compare with."""
    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config, slam_report
    from vmnav.shared.recording import inspect

    cfg = recorded_config(file)
    if cfg is None or cfg.mission.prior is not None:
        return None
    if topics.SIM_TRUTH not in {c.topic for c in inspect(file).channels}:
        return None
    try:
        return {"recorded": slam_report(file), "rerun": slam_report(out_file)}
    except ValueError:  # no slam/graph on one side: nothing to compare
        return None


def _quality_table(quality: dict[str, Any]) -> Table:
    table = Table("SLAM against the truth", "recorded", "re-run")
    for key, label, fmt in QUALITY:
        a, b = (getattr(quality[k], key) for k in ("recorded", "rerun"))
        table.add_row(label, fmt.format(a), fmt.format(b))
    return table


def _table(report: RerunReport) -> Table:
    table = Table("topic", "recorded", "re-run", "identical", "differ", "first difference")
    for t in report.topics:
        if not t.compared:
            table.add_row(t.topic, str(t.recorded), str(t.rerun), "-", "-",
                          "wall clock: not compared")
            continue
        first = "-" if t.first is None else (f"#{t.first.index} at {t.first.stamp_ns / 1e9:.1f}"
                                             f" s: {t.first.what}")
        table.add_row(t.topic, str(t.recorded), str(t.rerun), str(t.identical),
                      f"[bold]{t.differ}[/]" if t.differ else "0", first)
    return table


@rerun_app.command(rich_help_panel="Recordings")
def rerun(
    file: Annotated[Path, typer.Argument(help="a recording of a run (vmnav explore, vmnav "
                                         "mission, ...)")],
    service: Annotated[str, typer.Argument(help="the service to re-run (slam, mapper, planner, "
                                           "control, ...; not the clock master, sim)")],
    swap: Annotated[list[str] | None, typer.Option(
        "--swap", metavar="SERVICE=MODULE:FUNCTION", help="build the re-run service with this "
        "factory (called with name and ctx)" + _dflt("none: its own factory"))] = None,
    config: Annotated[Path | None, typer.Option(
        help="TOML or JSON file whose values replace the recorded config's"
        + _dflt("none: the recorded config"))] = None,
    out_file: Annotated[Path | None, typer.Option(
        "--out", help="recording of the re-run's outputs"
        + _dflt("FILE.rerun-SERVICE.mcap, beside FILE"))] = None,
    json_out: JsonOpt = False,
    expect_identical: Annotated[bool, typer.Option(
        "--expect-identical", help="exit 1 when any output differs from the recorded one "
        "(for CI)")] = False,
    force: ForceOpt = False,
) -> None:
    """Re-run one service offline: feed its recorded inputs, tick by tick as the lockstep
    delivered them, to a fresh (or swapped) instance, write its outputs to a recording, and
    compare them per topic with the recorded ones: how many are identical, how many differ, and
    the first that differs. With the same code and config every output is identical."""
    from vmnav.cli.common import print_json as _print_json
    from vmnav.cli.paths import derived_metadata
    from vmnav.shared.offline import check_rerunnable, rerun_config
    from vmnav.shared.wiring import RunContext, spec

    check_rerunnable(service)
    factory_name, factory = _swapped_factory(service, swap or [])
    cfg = rerun_config(file, config)
    out_file = _claim_one(file, out_file, file.with_suffix(f".rerun-{service}.mcap"), force)
    factory_name = factory_name or spec(service).factory
    meta = derived_metadata(file, "rerun", cfg.to_json(), service=service, factory=factory_name,
                            config=str(config) if config else "recorded")
    report = _start(file, service, RunContext(f"rerun-{service}", cfg, (service,)), out_file,
                    meta, factory)
    (console if json_out else out).print(_table(report))  # with --json, stdout: the JSON alone
    first = report.first_difference()
    where = "identical to the recording's" if first is None else (
        f"differ from the recording's, first on {first[0]} at {first[1].stamp_ns / 1e9:.1f} s")
    console.print(f"{service} re-run ({factory_name}): outputs {where}; written to {out_file}",
                  highlight=False, soft_wrap=True)
    quality = _slam_quality(file, out_file) if service == "slam" else None
    if quality is not None:
        (console if json_out else out).print(_quality_table(quality))
    if json_out:
        _print_json({"recording": str(file), "factory": factory_name,
                     "config": str(config) if config else None, "out": str(out_file),
                     **report.to_json(),
                     "first_difference": None if first is None else {
                         "topic": first[0], "t_s": first[1].stamp_ns / 1e9,
                         "what": first[1].what},
                     **({"slam": {k: r.to_json() for k, r in quality.items()}}
                        if quality is not None else {})})
    if expect_identical and not report.identical:
        assert first is not None
        console.print(f"[bold red]error:[/] the re-run of {service} differs from the recording "
                      f"(first on {first[0]} at {first[1].stamp_ns / 1e9:.1f} s)",
                      highlight=False, soft_wrap=True)
        raise typer.Exit(1)


@rerun_app.command(rich_help_panel="Recordings")
def replan(
    file: Annotated[Path, typer.Argument(help="a mission recording (vmnav mission)")],
    planner: Annotated[str | None, typer.Option("--planner", help="vm, vm-rel, "
                                                "vm-heading, vm-heading-rel, vm-rel-search, "
                                                "vm-heading-rel-search, sd or em"
                                                + _dflt("the recorded one"))] = None,
    out_file: Annotated[Path | None, typer.Option("--out", help="recording of the new planner "
                                                  "outputs"
                                                  + _dflt("FILE.replan-PLANNER.mcap, beside "
                                                          "FILE"))] = None,
    json_out: JsonOpt = False,
    force: ForceOpt = False,
) -> None:
    """Re-plan a mission offline: feed its recorded planner inputs, tick by tick, to a fresh
    planner, write the new planner outputs to a recording, and compare every replan's decision
    with the recorded one. With the recorded planner and config they must all be equal (exit 1
    if not); with another planner the table shows where it would have chosen differently."""
    from vmnav.cli.common import check_planner as _check_planner
    from vmnav.cli.common import print_json as _print_json
    from vmnav.cli.paths import derived_metadata
    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.offline import decision_table
    from vmnav.shared.recording import iter_envelopes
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
    out_file = _claim_one(file, out_file, file.with_suffix(f".replan-{planner}.mcap"), force)
    meta = derived_metadata(file, "replan", new_cfg.to_json(), planner=planner,
                            recorded_planner=recorded_planner)
    report = _start(file, "planner", RunContext("replan", new_cfg, ("planner",)), out_file, meta,
                    keep=(topics.PATH,))
    recorded = (e for e in iter_envelopes(file) if e.topic == topics.PATH
                and e.publisher == "planner")
    rows = decision_table(recorded, report.kept)
    table = Table("replan", "t (s)", f"recorded ({recorded_planner})", f"new ({planner})", "same")
    for r in rows:
        table.add_row(str(r.replan), f"{r.t_s:.1f}", r.recorded, r.new,
                      "yes" if r.same else "[bold]no[/]")
    (console if json_out else out).print(table)  # with --json, stdout carries the JSON alone
    differ = sum(not r.same for r in rows)
    console.print(f"{len(rows) - differ} of {len(rows)} replans chose the same; outputs "
                  f"{'identical to' if report.identical else 'differ from'} the recording's; "
                  f"written to {out_file}")
    if json_out:
        _print_json({"recording": str(file), "planner": planner,
                     "recorded_planner": recorded_planner, "replans": len(rows),
                     "same": len(rows) - differ, "identical": report.identical,
                     "out": str(out_file), "decisions": [r.to_json() for r in rows]})
    if planner == recorded_planner and not report.identical:
        console.print("[bold red]error:[/] the same planner and config decided differently: "
                      "the planner is not deterministic")
        raise typer.Exit(1)


@rerun_app.command(rich_help_panel="Recordings")
def vmap(
    file: Annotated[Path, typer.Argument(help="a recording with slam/graph and slam/occupancy "
                                         "(an exploration, say)")],
    out_file: Annotated[Path | None, typer.Option("--out", help="recording to write with "
                                                  "map/virtual"
                                                  + _dflt("FILE.vmap.mcap, beside FILE"))] = None,
    png: Annotated[Path | None, typer.Option(help="PNG to draw"
                                             + _dflt("the --out file with .png"))] = None,
    force: ForceOpt = False,
) -> None:
    """Build the virtual map from the last graph and occupancy grid of a recording, write
    it as a recording with map/virtual, and draw it."""
    import numpy as np

    from vmnav.cli.common import claim_outputs as _claim
    from vmnav.cli.paths import Output, derived_metadata, guard_input
    from vmnav.cli.plots import plot_virtual_map
    from vmnav.shared.analysis import build_virtual_map
    from vmnav.shared.recording import read_metadata
    from vmnav.shared.world import WorldError, load_world

    read_metadata(file)  # a missing or bad file fails here, before anything is written
    record_out = Output(out_file or file.with_suffix(".vmap.mcap"), out_file is not None)
    png_out = Output(png or record_out.path.with_suffix(".png"),
                     png is not None or out_file is not None, "--png")
    guard_input(file, [record_out, png_out])
    _claim([record_out, png_out], force)
    out_file, png = record_out.path, png_out.path
    with console.status("building the virtual map"):
        built = build_virtual_map(file)
    cfg, graph, vm = built.config, built.graph, built.vm
    built.write(out_file, derived_metadata(file, "vmap", cfg.to_json(),
                                           keyframes=str(len(graph.keys))))
    try:
        world = load_world(cfg.mission.world)
    except WorldError:
        world = None
    plot_virtual_map(vm, world, np.array(graph.poses)[:, :2], png,
                     prior_logdet=4 * float(np.log(cfg.mapper.prior_sigma_m)))
    observed, share = built.well_localised()
    share = (f", {100 * share:.0f} % of them with log det Sigma_v <= 0 (about 1 m or better)"
             if observed else "")
    console.print(f"virtual map {vm.cov_xx.shape[1]} x {vm.cov_xx.shape[0]} cells of "
                  f"{vm.resolution_m:g} m from {len(graph.keys)} keyframes in "
                  f"{built.wall_s:.2f} s; {observed} cells observed{share}; wrote "
                  f"{out_file} and {png}")
