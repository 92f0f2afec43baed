"""Missions end to end on the fixture world: a prior exploration, then the planner steering to a
goal under both runners, offline re-planning of the recording, and the CLI's errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vmnav.shared import graph_feed, topics
from vmnav.shared.analysis import mission_report
from vmnav.shared.config import load_config
from vmnav.shared.recording import inspect, iter_envelopes, payload_digest
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import run_cli

FIXTURES = Path(__file__).parent / "fixtures"
POOL = str(FIXTURES / "pool.toml")


def mission_config(prior: Path, goal: int, strategy: str = "vm", sim_s: float = 200.0):
    return load_config(run={"max_sim_time_s": sim_s},
                       mission={"world": POOL, "route": "planner", "goal": goal,
                                "prior": str(prior)},
                       planner={"strategy": strategy})


@pytest.fixture(scope="module")
def prior(pool_prior) -> Path:
    return pool_prior


@pytest.fixture(scope="module")
def missions(prior, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("missions")
    results = {}
    for runner in ("inproc", "zenoh"):
        path = tmp / f"{runner}.mcap"
        results[runner] = (launch("mission", graph("mission"), mission_config(prior, 2),
                                  runner, path), path)
    return results


def test_mission_reaches_its_goal_identically_under_both_runners(missions):
    for result, _ in missions.values():
        assert result.status is not None and result.status.state == "reached"
    assert payload_digest(missions["inproc"][1]) == payload_digest(missions["zenoh"][1])


def test_mission_records_the_planner_and_follows_it(missions):
    _, path = missions["zenoh"]
    counts = {c.topic: c.count for c in inspect(path).channels}
    assert counts[topics.VIRTUAL_MAP] == 1  # built once, from the prior
    assert counts[topics.CANDIDATES] == counts[topics.PATH] >= 2
    paths = [e.decode() for e in iter_envelopes(path) if e.topic == topics.PATH]
    assert paths[0].trigger == "start" and paths[-1].final
    goal = np.array([70.0, 35.0])
    assert np.hypot(*(np.array(paths[-1].path[-1]) - goal)) < 1e-6
    for e in iter_envelopes(path):
        if e.topic == topics.CANDIDATES:
            c = e.decode()
            utilities = [k.utility for k in c.candidates]
            assert c.chosen == int(np.argmax(utilities))
            for k in c.candidates:
                assert k.utility == pytest.approx(-k.uncertainty - 3.0 * k.length_m)
    report = mission_report(path)
    assert report.replans == counts[topics.PATH]
    assert 0 < report.uncertainty_mean <= report.uncertainty_max
    assert report.rmse_m < 5.0 and report.distance_m > 50.0
    # the first slam/graph holds the prior's keyframes and the mission's first
    first = next(e for e in iter_envelopes(path) if e.topic == topics.SLAM_GRAPH).decode()
    prior_graph = [e for e in iter_envelopes(path) if e.topic in graph_feed.TOPICS]
    assert len(first.keys) > 20 and len(prior_graph) > 5


def test_a_mission_heads_for_several_goals_in_turn(prior, tmp_path):
    """mission.goals [1, 2]: the mission service hands goal 2 to the planner once goal 1 is
    reached, and the planner plans afresh for it."""
    cfg = load_config(run={"max_sim_time_s": 300.0}, planner={"strategy": "sd"},
                      mission={"world": POOL, "route": "planner", "goals": [1, 2],
                               "prior": str(prior)})
    path = tmp_path / "two-goals.mcap"
    result = launch("mission", graph("mission"), cfg, "inproc", path)
    assert result.status is not None and result.status.state == "reached"
    assert result.status.goal_index == 1
    goals = [e.decode() for e in iter_envelopes(path) if e.topic == topics.GOAL]
    assert [(g.x_m, g.y_m) for g in goals] == [(70.0, 10.0), (70.0, 35.0)]
    paths = [e.decode() for e in iter_envelopes(path) if e.topic == topics.PATH]
    assert [p.trigger for p in paths].count("start") == 2
    assert [p.final for p in paths].count(True) >= 2
    truth = np.array([(e.decode().x_m, e.decode().y_m) for e in iter_envelopes(path)
                      if e.topic == topics.SIM_TRUTH])
    for goal in ((70.0, 10.0), (70.0, 35.0)):
        assert np.hypot(*(truth - goal).T).min() < 4.0


def test_replan_reproduces_the_recorded_decisions(missions, tmp_path):
    _, path = missions["inproc"]
    out = tmp_path / "again.mcap"
    proc = run_cli("replan", str(path), "--out", str(out), "--json", timeout=300, check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["identical"] and summary["same"] == summary["replans"] >= 2
    recorded = [e.payload for e in iter_envelopes(path) if e.topic == topics.PATH]
    again = [e.payload for e in iter_envelopes(out) if e.topic == topics.PATH]
    assert again == recorded


def test_replan_with_another_planner_says_where_it_differs(missions, tmp_path):
    _, path = missions["inproc"]
    proc = run_cli("replan", str(path), "--planner", "sd", "--out", str(tmp_path / "sd.mcap"),
                   "--json", timeout=300, check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["recorded_planner"] == "vm" and summary["planner"] == "sd"
    assert not summary["identical"] and summary["same"] < summary["replans"]
    kinds = {d["new"].split()[0] for d in summary["decisions"] if d["new"] != "-"}
    assert kinds == {"sd"}


def test_mission_command_explores_first_then_plans(tmp_path):
    proc = run_cli("mission", POOL, "--goal", "3", "--planner", "sd", "--runner", "inproc",
                   "--json", timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["reached"] and summary["planner"] == "sd" and summary["goal"] == 3
    for key in ("distance_m", "sim_time_s", "wall_s", "uncertainty_mean", "uncertainty_max",
                "uncertainty_final", "rmse_m", "final_error_m", "replans", "utility_ms_mean"):
        assert isinstance(summary[key], (int, float)), key
    assert (tmp_path / "recordings" / "explore-pool-0.mcap").exists()
    assert (tmp_path / summary["recording"]).exists()
    assert (tmp_path / summary["png"]).stat().st_size > 10_000
    assert "no exploration of pool" in proc.stderr


def test_mission_rejects_bad_priors(prior, tmp_path):
    proc = run_cli("mission", POOL, "--prior", str(tmp_path / "nope.mcap"), "--runner", "inproc")
    assert proc.returncode == 1 and "nope.mcap: no such file" in proc.stderr
    assert "Traceback" not in proc.stderr
    # a recording without SLAM: the toy demo
    toy = tmp_path / "toy.mcap"
    run_cli("demo", "--runner", "inproc", "--record", str(toy), check=True)
    proc = run_cli("mission", POOL, "--prior", str(toy), "--runner", "inproc")
    assert proc.returncode == 1 and "cannot be a mission's prior" in proc.stderr
    # an exploration of another world
    other = tmp_path / "basin.toml"
    other.write_text((FIXTURES / "pool.toml").read_text().replace('name = "pool"',
                                                                  'name = "basin"'))
    proc = run_cli("mission", str(other), "--prior", str(prior), "--runner", "inproc")
    assert proc.returncode == 2 and "explored pool, not basin" in proc.stderr
    # a prior cut short
    cut = tmp_path / "cut.mcap"
    shutil.copy(prior, cut)
    with open(cut, "r+b") as f:
        f.truncate(cut.stat().st_size // 2)
    proc = run_cli("mission", POOL, "--prior", str(cut), "--runner", "inproc")
    assert proc.returncode == 1 and "truncated" in proc.stderr


def test_mission_rejects_bad_goals_and_planners(prior, tmp_path):
    proc = run_cli("mission", POOL, "--goal", "4", "--prior", str(prior))
    assert proc.returncode == 2 and "--goal" in proc.stderr
    proc = run_cli("mission", POOL, "--planner", "ems", "--prior", str(prior))
    assert proc.returncode == 2
    assert ("choose one of vm, vm-rel, vm-heading, vm-heading-rel, vm-rel-search, "
            "vm-heading-rel-search, sd, em") in " ".join(proc.stderr.split())
    walled = tmp_path / "walled.toml"
    walled.write_text((FIXTURES / "pool.toml").read_text().replace(
        "goals = [[70, 10], [70, 35], [10, 35]]", "goals = [[70, 10], [40, 47], [10, 35]]"))
    proc = run_cli("mission", str(walled), "--goal", "2", "--prior", str(prior))
    assert proc.returncode == 2 and "inside a structure" in proc.stderr


def test_a_planner_failure_ends_the_mission_with_its_reason(prior, tmp_path):
    # one replan allowed: the goal is 60 m off, the first path ends 25 m along (d_sd), and the
    # replan at its end is one too many
    cfg = mission_config(prior, 1, "sd", sim_s=90.0).with_overrides(
        planner={"max_replans": 1})
    path = tmp_path / "fail.mcap"
    result = launch("mission", graph("mission"), cfg, "inproc", path)
    assert result.status.state == "failed" and result.stop_reason == "terminal"
    assert result.status.reason == "planner: no arrival after 1 replans (planner.max_replans)"
    failed = [e.decode() for e in iter_envelopes(path) if e.topic == topics.PATH][-1]
    assert failed.kind == "none" and failed.failure == "too_many_replans"  # typed, recorded
    assert inspect(path).truncated is False  # the recording is finished


def test_a_mission_out_of_time_says_so_and_exits_non_zero(prior, tmp_path):
    proc = run_cli("mission", POOL, "--goal", "2", "--prior", str(prior), "--runner", "inproc",
                   "--max-sim-time", "5", "--record", str(tmp_path / "short.mcap"), "--json",
                   timeout=300)
    assert proc.returncode == 1, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not summary["reached"] and "time limit (5 s simulated)" in summary["reason"]
    assert summary["sim_time_s"] == pytest.approx(5.0, abs=0.2)
