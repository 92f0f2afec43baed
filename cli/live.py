"""`--foxglove [PORT]` for the run commands and `vmnav replay`, and `vmnav recover`.

The live server (`shared/live.py`) is its own process, subscribed to the run's Zenoh namespace.
For a run whose launcher would host the Zenoh router itself, this module hosts the router instead
(a plain Zenoh router session here, no callbacks) and points the run at it through
`zenoh.router_endpoint`, so the services and the live server meet there; with a user's router or
Zenoh config file, the live server joins that.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from vmnav.shared.errors import ConfigError, RunError
from vmnav.shared.netcheck import DEFAULT_HOST, FOXGLOVE_PORT, check_port_free

READY_TIMEOUT_S = 60.0
_requested: dict[str, int] = {}


def _remember(value: int | None) -> int | None:
    if value is not None:
        if not 1 <= value <= 65535:
            raise typer.BadParameter(f"{value} is not a TCP port (1..65535)",
                                     param_hint="--foxglove")
        _requested["port"] = value
    return value


FoxgloveOpt = Annotated[int | None, typer.Option(
    "--foxglove", metavar="[PORT]", callback=_remember,
    help=f"watch live in Foxglove: a WebSocket server on ws://{DEFAULT_HOST}:PORT "
         f"(zenoh runner) \\[default: off; PORT {FOXGLOVE_PORT} when given alone]")]


def expand_foxglove_flag(argv: list[str]) -> list[str]:
    """`--foxglove` with no PORT after it gets the default port: typer's options take a value
    or none, never an optional one."""
    out = list(argv)
    for i, arg in enumerate(out):
        if arg == "--foxglove" and (i + 1 == len(out) or not out[i + 1].isdigit()):
            out.insert(i + 1, str(FOXGLOVE_PORT))
            break
    return out


def _spawn_live(namespace: str, connect: list[str], config_file: Path | None, port: int,
                viz_args: list[str], log: Path) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "vmnav.shared.live", "--namespace", namespace,
           "--host", DEFAULT_HOST, "--port", str(port), *viz_args]
    for ep in connect:
        cmd += ["--connect", ep]
    if config_file:
        cmd += ["--zenoh-config", str(config_file)]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as err_file:  # the child keeps its own descriptor
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_file, text=True)
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(READY_TIMEOUT_S)
    if not line or not line[0]:
        proc.kill()
        proc.wait()
        err = log.read_text().strip().splitlines()
        why = err[-1].removeprefix("error: ") if err else "it did not start"
        raise RunError(f"the live Foxglove server did not start: {why} (log: {log})")
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def viz_args(config: Any, services: tuple[str, ...]) -> list[str]:
    """The live server's options for deriving viz/* like the recorder of this run."""
    args = ["--tick-ns", str(config.run.tick_ns),
            "--graph-period-ns", str(round(config.recorder.viz_graph_period_s * 1e9))]
    if "sim" in services:
        args += ["--world", config.mission.world]
    if "slam" not in services:
        args.append("--tf-from-truth")
    return args


def _log_path(recording: Path | None, namespace: str) -> Path:
    """The live server's log, beside the run's service logs."""
    base = recording.parent if recording else Path("recordings")
    return base / ".logs" / namespace / "foxglove.log"


@contextlib.contextmanager
def watched(config: Any, runner: str, namespace: str, services: tuple[str, ...],
            recording: Path | None = None) -> Iterator[Any]:
    """The run's config, with a live server watching `namespace` while the block runs."""
    port = _requested.get("port")
    if port is None:
        yield config
        return
    if runner != "zenoh":
        raise ConfigError("--foxglove watches the run's Zenoh namespace: use --runner zenoh")
    check_port_free(DEFAULT_HOST, port)
    from vmnav.shared.zenoh_runner import free_port, open_session, session_config

    # the viewer is there before the run: let it hear the first tick too (the goal)
    config = config.with_overrides(zenoh={"publish_data_topics": True})
    zcfg = config.zenoh
    router = None
    if not (zcfg.router_endpoint or zcfg.config_file):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = open_session(session_config("router", [endpoint]))
        config = config.with_overrides(zenoh={"router_endpoint": endpoint})
    connect = [config.zenoh.router_endpoint] if config.zenoh.router_endpoint else []
    try:
        proc = _spawn_live(namespace, connect, zcfg.config_file, port,
                           viz_args(config, services), _log_path(recording, namespace))
        try:
            yield config
        finally:
            _stop(proc)
    finally:
        if router is not None:
            router.close()


def launch_watched(graph: str, services: tuple[str, ...], config: Any, runner: str,
                   recording: Path | None, on_tick: Any = None, run_id: str | None = None,
                   spawn: bool = True, command: str | None = None) -> Any:
    """`shared.runs.launch`, watched live in Foxglove when --foxglove was given."""
    from vmnav.shared.runs import launch, new_run_id

    run_id = run_id or new_run_id(graph)
    with watched(config, runner, run_id, services, recording) as cfg:
        return launch(graph, services, cfg, runner, recording, on_tick, run_id, spawn, command)


@contextlib.contextmanager
def replay_watched(file: Path, namespace: str, listen: list[str]) -> Iterator[list[str]]:
    """For `vmnav replay --foxglove`: the replay's listen endpoints, with a live server that
    connects to them while the block runs."""
    port = _requested.get("port")
    if port is None:
        yield listen
        return
    check_port_free(DEFAULT_HOST, port)
    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.config import load_config
    from vmnav.shared.recording import inspect, read_metadata
    from vmnav.shared.wiring import graph
    from vmnav.shared.zenoh_runner import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    has_viz = any(c.topic.startswith("viz/") for c in inspect(file).channels)
    cfg = recorded_config(file) or load_config()
    try:
        services = graph(read_metadata(file).get("vmnav.run", {}).get("graph", ""))
    except ConfigError:  # an unknown or missing graph name: no world, transforms from the truth
        services = ()
    args = ["--no-viz"] if has_viz else viz_args(cfg, services)
    proc = _spawn_live(namespace, [endpoint], None, port, args, _log_path(file, namespace))
    try:
        yield [*listen, endpoint]
    finally:
        _stop(proc)


def recover_command(file: Path, out: Path | None, json_out: bool, console: Any) -> None:
    """`vmnav recover`: rewrite a truncated recording into a finished, indexed MCAP."""
    from vmnav.shared.recording import recover

    out = out or file.with_name(file.stem + "-recovered.mcap")
    r = recover(file, out)
    if json_out:
        print(json.dumps(r.to_json()))
    end = "no messages" if r.end_ns is None else f"up to {r.end_ns / 1e9:.2f} s simulated"
    if r.complete:
        console.print(f"{file} was complete: all {r.messages} messages copied to {out}")
    else:
        console.print(f"kept {r.messages} messages ({end}) of {file} ({r.bytes_read} bytes, "
                      f"cut off: {r.why}); wrote {out}, finished and indexed")
