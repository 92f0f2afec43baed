"""`vmnav rerun`: one service re-run offline on a recording's inputs. With the same code and
config its outputs are the recorded ones, message for message; with a changed config value the
report names each topic that differs and the first message that does."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from vmnav.shared import topics
from vmnav.shared.config import load_config
from vmnav.shared.recording import iter_envelopes, read_metadata
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import run_cli
from .test_outputs import _one_line_error

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A short exploration of the pool over Zenoh, and a short mission on it in process whose
    mapper rebuilds the virtual map on every graph (so that there are several to compare)."""
    tmp = tmp_path_factory.mktemp("rerun")
    explore = tmp / "explore.mcap"
    launch("explore", graph("explore"),
           load_config(run={"max_sim_time_s": 40.0}, mission={"world": POOL},
                       control={"pose_source": "slam/pose"}), "zenoh", explore)
    mission = tmp / "mission.mcap"
    launch("mission", graph("mission"),
           load_config(run={"max_sim_time_s": 30.0}, mapper={"rebuild_on_graph": True},
                       mission={"world": POOL, "route": "planner", "goal": 2,
                                "prior": str(explore)}), "inproc", mission)
    return {"explore": explore, "mission": mission}


def _summary(proc: subprocess.CompletedProcess) -> dict:
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _recorded(path: Path, publisher: str, topic: str) -> list[tuple[int, bytes]]:
    return [(e.stamp_ns, e.payload) for e in iter_envelopes(path)
            if e.publisher == publisher and e.topic == topic]


def test_rerun_of_the_mapper_reproduces_every_virtual_map(runs, tmp_path):
    out = tmp_path / "mapper.mcap"
    proc = run_cli("rerun", str(runs["mission"]), "mapper", "--out", str(out), "--json",
                   "--expect-identical", timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = _summary(proc)
    assert summary["identical"] and summary["first_difference"] is None
    by_topic = {t["topic"]: t for t in summary["topics"]}
    maps = by_topic[topics.VIRTUAL_MAP]
    assert maps["recorded"] == maps["rerun"] == maps["identical"] >= 2 and maps["differ"] == 0
    assert not by_topic[topics.timing("mapper")]["compared"]
    recorded = _recorded(runs["mission"], "mapper", topics.VIRTUAL_MAP)
    assert _recorded(out, "mapper", topics.VIRTUAL_MAP) == recorded
    meta = read_metadata(out)
    assert meta["vmnav.rerun"]["service"] == "mapper"
    assert meta["vmnav.rerun"]["factory"] == "vmnav.services.mapper.service:make"


@pytest.mark.parametrize("run", ["explore", "mission"])
def test_rerun_of_slam_reproduces_its_outputs(runs, run, tmp_path):
    # the exploration's SLAM starts from nothing; the mission's from the prior's graph
    out = tmp_path / "slam.mcap"
    proc = run_cli("rerun", str(runs[run]), "slam", "--out", str(out), "--json",
                   "--expect-identical", timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = _summary(proc)
    assert summary["identical"]
    by_topic = {t["topic"]: t for t in summary["topics"]}
    for topic in (topics.SLAM_POSE, topics.SLAM_GRAPH, topics.SLAM_SCAN, topics.SLAM_OCCUPANCY):
        t = by_topic[topic]
        assert t["recorded"] == t["rerun"] == t["identical"] > 0 and t["differ"] == 0, t
    assert _recorded(out, "slam", topics.SLAM_GRAPH) == _recorded(runs[run], "slam",
                                                                    topics.SLAM_GRAPH)
    assert "outputs identical to the recording's" in proc.stderr


def _first_differing(a: list[tuple[int, bytes]], b: list[tuple[int, bytes]]) -> int:
    return next(k for k, (x, y) in enumerate(zip(a, b, strict=False)) if x != y)


def test_rerun_of_slam_with_another_icp_noise_says_where_outputs_start_to_differ(runs,
                                                                                  tmp_path):
    # a looser ICP noise: nothing changes until the first ICP factor enters the graph
    changed = tmp_path / "icp.toml"
    changed.write_text("[slam]\nicp_sigmas = [0.5, 0.5, 0.03]\n")
    out = tmp_path / "icp.mcap"
    args = ("rerun", str(runs["explore"]), "slam", "--config", str(changed), "--out", str(out))
    proc = run_cli(*args, "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr  # differences alone are no failure
    summary = _summary(proc)
    assert not summary["identical"]
    by_topic = {t["topic"]: t for t in summary["topics"]}
    starts = {}
    for topic in (topics.SLAM_POSE, topics.SLAM_GRAPH):
        t = by_topic[topic]
        old, new = _recorded(runs["explore"], "slam", topic), _recorded(out, "slam", topic)
        k = _first_differing(old, new)
        assert t["first_difference"]["index"] == k > 0  # the first messages are the recorded
        assert t["first_difference"]["stamp_ns"] == old[k][0] > 0
        # messages are paired in order; a graph that goes out whole in one run and as a patch
        # in the other leaves the two with different counts
        assert t["identical"] == sum(x == y for x, y in zip(old, new, strict=False))
        assert t["differ"] == max(len(old), len(new)) - t["identical"] > 0
        starts[topic] = old[k][0]
    # the pool's keyframes are nearly all recent ones (their marginals recomputed at every
    # keyframe), so the graph goes out whole until after it diverges: slam/graph alone shows
    # where it does
    patches = [stamp for run in (runs["explore"], out)
               for stamp, _ in _recorded(run, "slam", topics.SLAM_GRAPH_PATCH)]
    assert all(stamp > starts[topics.SLAM_GRAPH] for stamp in patches)
    # the first ICP factor moves the keyframe's pose: pose estimate and graph diverge together
    assert starts[topics.SLAM_POSE] == starts[topics.SLAM_GRAPH]
    first = summary["first_difference"]
    assert first["t_s"] == starts[topics.SLAM_GRAPH] / 1e9
    assert first["topic"] in (topics.SLAM_GRAPH, topics.SLAM_OCCUPANCY, topics.SLAM_POSE,
                              topics.SLAM_SCAN) and "recorded" in first["what"]
    assert read_metadata(out)["vmnav.rerun"]["config"] == str(changed)
    # for CI: the same difference fails the run, in one line that says where
    proc = run_cli(*args, "--expect-identical", timeout=300)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    error = proc.stderr.strip().splitlines()[-1]
    assert error.startswith("error: the re-run of slam differs from the recording")
    assert f"first on {first['topic']} at {first['t_s']:.1f} s" in error


def test_a_swapped_service_is_compared_with_the_recorded_one(runs, tmp_path):
    out = tmp_path / "silent.mcap"
    factory = "tests.rerun_doubles:silent_mapper"
    proc = run_cli("rerun", str(runs["mission"]), "mapper", "--swap", f"mapper={factory}",
                   "--out", str(out), "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = _summary(proc)
    maps = {t["topic"]: t for t in summary["topics"]}[topics.VIRTUAL_MAP]
    assert maps["rerun"] == maps["identical"] == 0 and maps["differ"] == maps["recorded"] >= 2
    assert maps["first_difference"]["what"] == "missing from the re-run"
    assert summary["factory"] == factory and read_metadata(out)["vmnav.rerun"]["factory"] == factory


@pytest.mark.parametrize(("args", "needles"), [
    (("sim",), ("sim is the clock master",)),
    (("nope",), ("unknown service 'nope'", "slam")),
    (("recorder",), ("recorder publishes nothing",)),
    (("slam", "--swap", "mapper=tests.rerun_doubles:silent_mapper"),
     ("re-runs slam alone",)),
    (("mapper", "--swap", "mapper=no_such_module:make"), ("does not import",)),
    (("mapper", "--swap", "mapper=tests.rerun_doubles:not_a_service"),
     ("did not return a Service",)),
    (("mapper", "--swap", "mapper"), ("NAME=module:factory",)),
], ids=["clock-master", "unknown", "sink", "swap-another", "no-module", "not-a-service",
        "bad-swap"])
def test_rerun_errors_are_one_line(runs, tmp_path, args, needles):
    proc = run_cli("rerun", str(runs["mission"]), *args, "--out", str(tmp_path / "x.mcap"))
    _one_line_error(proc, *needles)


def test_rerun_of_a_missing_file_is_one_line(tmp_path):
    _one_line_error(run_cli("rerun", str(tmp_path / "nope.mcap"), "slam"), "nope.mcap")


def test_a_config_cannot_change_the_recorded_tick(runs, tmp_path):
    changed = tmp_path / "tick.toml"
    changed.write_text("[run]\ntick_hz = 5.0\n")
    proc = run_cli("rerun", str(runs["mission"]), "mapper", "--config", str(changed), "--out",
                   str(tmp_path / "x.mcap"))
    _one_line_error(proc, "changes the tick")
    assert not (tmp_path / "x.mcap").exists()


def test_rerun_writes_beside_its_input_and_replaces_only_when_told(runs, tmp_path):
    mission = tmp_path / "m.mcap"
    mission.write_bytes(runs["mission"].read_bytes())
    proc = run_cli("rerun", str(mission), "mapper", timeout=300)
    assert proc.returncode == 0, proc.stderr
    default = tmp_path / "m.rerun-mapper.mcap"
    assert f"will write {default}" in proc.stderr
    assert read_metadata(default)["vmnav.run"]["command"].startswith("vmnav rerun ")
    _one_line_error(run_cli("rerun", str(mission), "mapper"), "exists", "--force")
    assert run_cli("rerun", str(mission), "mapper", "--force", timeout=300).returncode == 0
    _one_line_error(run_cli("rerun", str(mission), "mapper", "--out", str(mission)),
                    "is the input file")


def test_a_difference_is_named_by_its_first_field_and_both_values():
    from vmnav.shared.messages import PlannedPath
    from vmnav.shared.msgdiff import describe

    a = PlannedPath(replan=1, kind="sd", waypoint=(9.5, 2.0), path=((0.0, 0.0), (9.5, 2.0)))
    moved = a.model_copy(update={"path": ((0.0, 0.0), (9.5, 2.25))})
    longer = a.model_copy(update={"path": (*a.path, (10.0, 2.0))})
    assert describe(topics.PATH, a.encode(), a.encode()) == "identical"
    what = describe(topics.PATH, a.encode(), moved.encode())
    assert what == "path[1][1]: 2 recorded, 2.25 re-run"
    what = describe(topics.PATH, a.encode(), longer.encode())
    assert what == "path: 2 items recorded, 3 re-run"
