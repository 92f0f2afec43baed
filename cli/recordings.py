"""The recording commands: inspect, digest, replay, recover, record and plot."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table

from vmnav.cli.common import (
    DEFAULT_ENDPOINT,
    FileArg,
    ForceOpt,
    check_speed,
    claim_outputs,
    console,
    dflt,
    out,
    print_json,
    zenoh_session,
)
from vmnav.cli.live import FoxgloveOpt


def plot(
    file: Annotated[Path, typer.Argument(help="an MCAP recording of a drive, an exploration or "
                                         "a mission")],
    out_png: Annotated[Path | None, typer.Option("--out", help="PNG to write"
                                                 + dflt("FILE.plot.png, beside FILE (never "
                                                         "the mission's own FILE.png)"))] = None,
    allow_truncated: Annotated[bool, typer.Option(help="draw the readable part of a file "
                                                  "cut short")] = False,
    force: ForceOpt = False,
) -> None:
    """Draw a recording: structures, sonar coverage, the true path, the dead-reckoning path
    (DVL + IMU), and the SLAM estimate with its loop closures when present."""
    from vmnav.cli.paths import Output, guard_input
    from vmnav.cli.plots import plot_run
    from vmnav.shared.analysis import load_run, no_truth_reason
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.recording import inspect as inspect_recording
    from vmnav.shared.world import load_world

    inspect_recording(file, allow_truncated)  # a bad file fails here with its one-line error
    outputs = [Output(out_png or file.with_suffix(".plot.png"), out_png is not None)]
    guard_input(file, outputs)
    claim_outputs(outputs, force)
    run = load_run(file, allow_truncated)
    if run.config is None:
        raise RecordingError(f"{file}: no vmnav config in it: nothing to draw")
    if len(run.truth.xy) == 0:
        raise RecordingError(no_truth_reason(file) + ": nothing to draw")
    png = plot_run(run, load_world(run.config.mission.world), outputs[0].path,
                   _loop_closures(file, allow_truncated))
    console.print(f"wrote {png}")


def _loop_closures(file: Path, allow_truncated: bool):  # type: ignore[no-untyped-def]
    """The last graph's keyframe positions (its patches applied) and its loop factors' key
    pairs, if any."""
    from vmnav.shared import graph_feed
    from vmnav.shared.recording import iter_envelopes

    found = graph_feed.last(iter_envelopes(file, allow_truncated))
    return found[0] if found else None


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
        print_json(info.to_json())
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


def digest(
    file: FileArg,
    include_timing: Annotated[bool, typer.Option(help="include wall-clock timing topics")] = False,
) -> None:
    """SHA-256 of a recording's payloads (stamp order): equal digests, identical runs."""
    from vmnav.shared.recording import payload_digest

    print(payload_digest(file, include_timing))


def replay(
    file: FileArg,
    speed: Annotated[float, typer.Option(callback=check_speed,
                                         help="simulated seconds per wall second")] = 1.0,
    fast: Annotated[bool, typer.Option(help="publish as fast as the bus takes it")] = False,
    namespace: Annotated[str | None, typer.Option(help="run id to publish under"
                                                  + dflt("the recording's run id"))] = None,
    connect: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to"
                                                      + dflt(f"{DEFAULT_ENDPOINT}, unless "
                                                              "--zenoh-config"))] = None,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file"
                                                      + dflt("none"))] = None,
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
        session = zenoh_session("peer", listen, connect, zenoh_config)
        try:
            with Progress(console=console, transient=True) as bar:
                task = bar.add_task(f"replay {file.name}", total=info.messages)
                n = do_replay(file, session, ns, None if fast else speed, wait,
                              lambda i, total: bar.update(task, completed=i))
        finally:
            session.close()
    console.print(f"replayed {n} messages under vmnav/{ns}/")


def recover(
    file: FileArg,
    out_file: Annotated[Path | None, typer.Option("--out", help="the finished MCAP to write"
                                                  + dflt("FILE-recovered.mcap"))] = None,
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
    claim_outputs([Output(out, out_file is not None, "--out")], force)
    recover_command(file, out, json_out, console)


def record(
    namespace: Annotated[str, typer.Option(help="run id to record")],
    out_file: Annotated[Path, typer.Option("--out", "--record", help="MCAP file to write "
                                           "(replaced if it exists)")],
    listen: Annotated[list[str] | None, typer.Option(help="endpoint to listen on as a router"
                                                     + dflt(DEFAULT_ENDPOINT))] = None,
    connect: Annotated[list[str] | None, typer.Option(help="endpoint to connect to instead, as "
                                                      "a peer" + dflt("none: listen"))]
    = None,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config file"
                                                      + dflt("none"))] = None,
    idle_timeout: Annotated[float | None, typer.Option(help="stop after this many seconds "
                                                       "without a message"
                                                       + dflt("none: wait for the end of "
                                                               "the stream or Ctrl-C"))] = None,
) -> None:
    """Record everything published under a namespace (a replay, a run you did not launch) until
    the stream ends or Ctrl-C."""
    import signal
    import threading

    from vmnav.cli.paths import Output
    from vmnav.shared.replay import record_namespace

    claim_outputs([Output(out_file, True)], False)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if connect:
        session = zenoh_session("peer", ["tcp/127.0.0.1:0"], connect, zenoh_config)
    else:
        session = zenoh_session("router", listen or [DEFAULT_ENDPOINT], [], zenoh_config)
    try:
        n = record_namespace(session, namespace, out_file, stop, idle_timeout_s=idle_timeout)
    finally:
        session.close()
    console.print(f"recorded {n} messages to {out_file}")
