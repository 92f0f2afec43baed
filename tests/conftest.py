"""Shared helpers: run the real `vmnav` command, and short toy runs through the Python API."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vmnav.shared.config import VmnavConfig, load_config
from vmnav.shared.lockstep import RunResult
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

VMNAV = [sys.executable, "-m", "vmnav.cli"]


def run_cli(*args: str, timeout: float = 120, check: bool = False,
            cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, COLUMNS="200")
    proc = subprocess.run([*VMNAV, *args], capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=cwd)
    if check and proc.returncode != 0:
        raise AssertionError(f"vmnav {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def fresh_python(code: str, timeout: float = 120) -> str:
    """Run `code` in a fresh interpreter at the repo root (nothing imported or compiled yet; the
    tests package importable); its stdout, or an AssertionError with its stderr."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def toy_config(seed: int = 0, sim_s: float = 8.0, **toy: object) -> VmnavConfig:
    return load_config(run={"seed": seed, "max_sim_time_s": sim_s}, toy=toy)


def toy_run(runner: str, path: Path, cfg: VmnavConfig | None = None,
            graph_name: str = "toy", on_tick=None) -> RunResult:
    return launch(graph_name, graph(graph_name), cfg or toy_config(), runner, path, on_tick)


def attached_demo(tmp_path: Path, run_id: str, services: list[list[str]]) -> Path:
    """A 5 s toy demo whose launcher hosts a Zenoh router and starts nothing: `services` (argv
    lists; "{endpoint}" in them is the router's endpoint) join it as processes of their own.
    Every process must end with 0; returns the recording."""
    from vmnav.shared.zenoh_runner import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = tmp_path / "router.json5"
    router.write_text(f'{{ mode: "router", listen: {{ endpoints: ["{endpoint}"] }},'
                      ' scouting: { multicast: { enabled: false } } }')
    record = tmp_path / f"{run_id}.mcap"
    procs = [subprocess.Popen([a.replace("{endpoint}", endpoint) for a in argv],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for argv in services]
    try:
        proc = run_cli("demo", "--attach", "--run-id", run_id, "--zenoh-config", str(router),
                       "--max-sim-time", "5", "--record", str(record))
        assert proc.returncode == 0, proc.stderr
        for p in procs:
            p.wait(timeout=60)
            assert p.returncode == 0, p.stderr.read()
    finally:
        for p in procs:
            p.kill()
    return record


POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")


@pytest.fixture(scope="session")
def pool_prior(tmp_path_factory) -> Path:
    """A 90 s exploration of the pool fixture world with SLAM in the loop: the prior the mission
    tests start from (made once per test session)."""
    path = tmp_path_factory.mktemp("prior") / "explore-pool-0.mcap"
    cfg = load_config(run={"max_sim_time_s": 90.0}, mission={"world": POOL},
                      control={"pose_source": "slam/pose"})
    launch("explore", graph("explore"), cfg, "inproc", path)
    return path


@pytest.fixture
def cli():
    return run_cli
