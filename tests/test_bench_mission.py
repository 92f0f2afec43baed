"""`vmnav bench mission` runs a mission under both runners and reports start-up, real-time factor
and the peak memory of every process of the run (the figures themselves are never asserted)."""

from __future__ import annotations

import json
from pathlib import Path

from vmnav.shared.config import load_config
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import run_cli

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")


def test_bench_mission_reports_both_runners_and_all_processes(tmp_path):
    prior = tmp_path / "explore-pool-0.mcap"
    launch("explore", graph("explore"), load_config(
        run={"max_sim_time_s": 40.0}, mission={"world": POOL},
        control={"pose_source": "slam/pose"}), "inproc", prior)
    proc = run_cli("bench", "mission", "--world", POOL, "--goal", "2", "--prior", str(prior),
                   "--repeats", "1", "--max-sim-time", "12", "--json", timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)  # stdout is the JSON alone
    services = len(graph("mission"))
    server = 1 if load_config().zenoh.fork_server else 0  # the server the services fork from
    # the launcher, the fork server and the services
    for runner, processes in (("zenoh", 1 + server + services), ("inproc", 1)):
        m = figures[runner]
        assert 0 < m["first_tick_s"] <= m["startup_s"] < m["wall_s"]
        assert m["rtf"] > 0 and m["sim_s"] == 12.0
        assert m["runs"][0]["processes"] == processes
        assert m["peak_rss_mib"] > 100
    assert figures["zenoh"]["peak_rss_mib"] > figures["inproc"]["peak_rss_mib"]
    assert (tmp_path / "explore-pool-0.prior.npz").exists()  # the prior's compact copy
