"""The README's main job: the marina's exploration, then a mission to goal 1 on it, under both
runners. Slow (several minutes on 2 cores): CI runs it with `-m slow`. The exploration stops after
its first lap (1200 s simulated of the route's two): the same code as the whole one, at half the
time, so that CI stays within its budget."""

from __future__ import annotations

import json

import pytest

from vmnav.shared.recording import payload_digest

from .conftest import run_cli

pytestmark = pytest.mark.slow


def test_marina_mission_reaches_goal_1_identically_under_both_runners(tmp_path):
    run_cli("explore", "marina", "--runner", "inproc", "--out", str(tmp_path / "prior.mcap"),
            "--max-sim-time", "1200", timeout=1800, check=True)
    summaries = {}
    for runner in ("zenoh", "inproc"):
        proc = run_cli("mission", "marina", "--prior", str(tmp_path / "prior.mcap"),
                       "--runner", runner, "--record", str(tmp_path / f"{runner}.mcap"),
                       "--json", timeout=1800, check=True)
        summaries[runner] = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summaries["zenoh"]["reached"] and summaries["inproc"]["reached"]
    assert payload_digest(tmp_path / "zenoh.mcap") == payload_digest(tmp_path / "inproc.mcap")
    proc = run_cli("replan", str(tmp_path / "zenoh.mcap"), "--out", str(tmp_path / "re.mcap"),
                   "--json", timeout=600, check=True)
    assert json.loads(proc.stdout.strip().splitlines()[-1])["identical"]
