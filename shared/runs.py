"""Starting a run: its id, the metadata its recording carries, and the choice of runner."""

from __future__ import annotations

import functools
import json
import platform
import secrets
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from vmnav.shared import __version__
from vmnav.shared.config import VmnavConfig
from vmnav.shared.errors import ConfigError
from vmnav.shared.lockstep import RunResult, TickCallback, run_inproc
from vmnav.shared.swaps import SWAPS_RECORD, check_names, check_swaps, swap_record
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import WORLD_RECORD, world_record

RUNNERS = ("zenoh", "inproc")
_PACKAGES = ("eclipse-zenoh", "mcap", "protobuf", "numpy", "scipy", "pydantic", "gtsam",
             "open3d-cpu", "scikit-learn", "ompl", "filterpy")


def new_run_id(prefix: str) -> str:
    """A run id: unique per launch, so two runs on one machine never share a namespace."""
    return f"{prefix}-{secrets.token_hex(4)}"


def package_versions() -> dict[str, str]:
    out = {"vmnav": __version__, "python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


@functools.cache
def git_revision() -> str:
    """The revision of vmnav's source (with "-dirty" for uncommitted changes), "unknown" outside
    a git checkout. Taken once per process: what a process records is the code it loaded, and a
    long-running one (an experiment's Dask worker) must not stamp its later results with commits
    made while it ran."""
    src = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5,
        ).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


WORLDLESS_GRAPHS = ("toy", "bench")  # the toy plants: no vehicle, no world to record


def run_metadata(
    config: VmnavConfig, runner: str, graph: str, run_id: str, command: str | None = None
) -> dict[str, dict[str, str]]:
    """MCAP metadata records: how to reproduce the run. `command`: the command line that makes
    this run by itself, when it is not this process's (a mission's prior exploration)."""
    return {
        "vmnav.run": {
            "run_id": run_id,
            "graph": graph,
            "runner": runner,
            "seed": str(config.run.seed),
            "command": command or " ".join(["vmnav", *sys.argv[1:]]),
        },
        "vmnav.config": {"json": config.to_json()},
        "vmnav.versions": package_versions(),
        "vmnav.git": {"revision": git_revision()},
        **({} if graph in WORLDLESS_GRAPHS else {WORLD_RECORD: world_record(config.mission.world)}),
    }


def launch(
    graph: str,
    services: tuple[str, ...],
    config: VmnavConfig,
    runner: str,
    recording: Path | None,
    on_tick: TickCallback | None = None,
    run_id: str | None = None,
    spawn: bool = True,
    command: str | None = None,
) -> RunResult:
    """Run `services` under `runner` ("zenoh" or "inproc"), recording to `recording`."""
    if runner not in RUNNERS:
        raise ConfigError(f"unknown runner {runner!r}; choose one of {', '.join(RUNNERS)}")
    run_id = run_id or new_run_id(graph)
    if runner == "zenoh" and spawn:
        from vmnav.shared.zenoh_runner import prestart

        prestart(services, config)  # its imports overlap the checks below
    if config.mission.prior is not None:
        from vmnav.shared.prior import load_prior

        # a bad prior fails here, once; and its compact copy exists before the services read it
        load_prior(config.mission.prior)
    bare = RunContext(run_id, config, services, recording)
    check_names(config.zenoh.external, services, "--external")
    if config.zenoh.external and runner != "zenoh":
        raise ConfigError("--external: only a Zenoh run can wait for a service started "
                          "elsewhere; use --runner zenoh")
    check_swaps(bare)  # before any process starts (its trial builds read the prior)
    metadata = run_metadata(config, runner, graph, run_id, command)
    swaps = swap_record(bare)
    if swaps:
        metadata[SWAPS_RECORD] = swaps
    ctx = RunContext(run_id, config, services, recording, metadata)
    if runner == "inproc":
        return run_inproc(ctx, on_tick)
    from vmnav.shared.zenoh_runner import run_zenoh

    return run_zenoh(ctx, on_tick, spawn=spawn)


def dumps_result(result: RunResult) -> str:
    return json.dumps({"end_s": result.end_ns / 1e9, "ticks": result.ticks,
                       "stop": result.stop_reason,
                       "status": result.status.model_dump() if result.status else None})
