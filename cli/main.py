"""The `vmnav` command line: the app, its command groups in the order `vmnav --help` lists them
(run.py, worlds.py, recordings.py, bench_commands.py, experiment.py), and the entry point.

Every deliberate error (`VmnavError`) is printed as one line on stderr with a non-zero exit;
heavy imports happen inside the commands so that `vmnav --help` stays fast.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from vmnav.cli import recordings, run, worlds
from vmnav.cli.bench_commands import bench_app
from vmnav.cli.common import (
    ForceOpt,
    JsonSummaryOpt,
    console,
    out,
)
from vmnav.cli.common import check_planner as _check_planner
from vmnav.cli.common import claim_outputs as _claim
from vmnav.cli.common import dflt as _dflt
from vmnav.cli.common import print_json as _print_json
from vmnav.cli.experiment import experiment_app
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
app.add_typer(bench_app, name="bench", rich_help_panel="Measure")
app.add_typer(experiment_app, name="experiment", rich_help_panel="Run")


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


app.command(rich_help_panel="Run")(run.demo)
app.command(rich_help_panel="Worlds")(worlds.worlds)
app.command("config", rich_help_panel="Worlds")(worlds.config_command)
app.command(rich_help_panel="Worlds")(worlds.services)
app.command(rich_help_panel="Run")(run.drive)
app.command(rich_help_panel="Run")(run.explore)
app.command(rich_help_panel="Run")(run.mission)


@app.command(rich_help_panel="Recordings")
def replan(
    file: Annotated[Path, typer.Argument(help="a mission recording (vmnav mission)")],
    planner: Annotated[str | None, typer.Option("--planner", help="vm, vm-rel, sd "
                                                "or em" + _dflt("the recorded one"))] = None,
    out_file: Annotated[Path | None, typer.Option("--out", help="recording of the new planner "
                                                  "outputs"
                                                  + _dflt("FILE.replan-PLANNER.mcap, beside "
                                                          "FILE"))] = None,
    json_out: JsonSummaryOpt = False,
    force: ForceOpt = False,
) -> None:
    """Re-plan a mission offline: feed its recorded planner inputs, tick by tick, to a fresh
    planner, write the new planner outputs to a recording, and compare every replan's decision
    with the recorded one. With the recorded planner and config they must all be equal (exit 1
    if not); with another planner the table shows where it would have chosen differently."""
    from rich.progress import Progress

    from vmnav.cli.paths import Output, derived_metadata, guard_input
    from vmnav.shared import topics
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.offline import rerun
    from vmnav.shared.recording import RecordingWriter, iter_envelopes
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
    outputs = [Output(out_file or file.with_suffix(f".replan-{planner}.mcap"),
                      out_file is not None)]
    guard_input(file, outputs)
    _claim(outputs, force)
    out_file = outputs[0].path
    watched = (topics.PATH, topics.CANDIDATES)
    recorded = [e for e in iter_envelopes(file) if e.topic in watched and e.publisher == "planner"]
    ctx = RunContext("replan", new_cfg, ("planner",))
    meta = derived_metadata(file, "replan", new_cfg.to_json(), planner=planner,
                            recorded_planner=recorded_planner)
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
    (console if json_out else out).print(table)  # with --json, stdout carries the JSON alone
    differ = sum(not r["same"] for r in rows)
    console.print(f"{len(rows) - differ} of {len(rows)} replans chose the same; outputs "
                  f"{'identical to' if identical else 'differ from'} the recording's; "
                  f"written to {out_file}")
    if json_out:
        _print_json({"recording": str(file), "planner": planner,
                     "recorded_planner": recorded_planner, "replans": len(rows),
                     "same": len(rows) - differ, "identical": identical,
                     "out": str(out_file), "decisions": rows})
    if planner == recorded_planner and not identical:
        console.print("[bold red]error:[/] the same planner and config decided differently: "
                      "the planner is not deterministic")
        raise typer.Exit(1)


@app.command(rich_help_panel="Recordings")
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
    """Build the virtual map from the last slam/graph and slam/occupancy of a recording, write
    it as a recording with map/virtual, and draw it."""
    import numpy as np

    from vmnav.cli.paths import Output, derived_metadata, guard_input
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

    read_metadata(file)  # a missing or bad file fails here, before anything is written
    record_out = Output(out_file or file.with_suffix(".vmap.mcap"), out_file is not None)
    png_out = Output(png or record_out.path.with_suffix(".png"),
                     png is not None or out_file is not None, "--png")
    guard_input(file, [record_out, png_out])
    _claim([record_out, png_out], force)
    out_file, png = record_out.path, png_out.path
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
    meta = derived_metadata(file, "vmap", cfg.to_json(), keyframes=str(len(graph.keys)))
    writer = RecordingWriter(out_file, meta)
    writer.write(Envelope(topics.VIRTUAL_MAP, stamp, vm.encode(), "mapper", 0))
    writer.close()
    try:
        world = load_world(cfg.mission.world)
    except WorldError:
        world = None
    plot_virtual_map(vm, world, np.array(graph.poses)[:, :2], png,
                     prior_logdet=4 * float(np.log(cfg.mapper.prior_sigma_m)))
    observed = int((vm.logdet < np.log(cfg.mapper.prior_sigma_m**4) - 1e-9).sum())
    console.print(f"virtual map {vm.cov_xx.shape[1]} x {vm.cov_xx.shape[0]} cells of "
                  f"{vm.resolution_m:g} m from {len(graph.keys)} keyframes in {wall:.2f} s; "
                  f"{observed} cells observed; wrote {out_file} and {png}")


app.command(rich_help_panel="Recordings")(recordings.plot)
app.command(rich_help_panel="Run")(run.service)
for _command in (recordings.inspect, recordings.digest, recordings.replay, recordings.recover,
                 recordings.record):
    app.command(rich_help_panel="Recordings")(_command)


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
        from rich.markup import escape

        console.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
