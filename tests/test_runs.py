"""Two runners, one behaviour: the same seed gives the same recorded payloads, twice under each
runner and across them; a different seed does not."""

from __future__ import annotations

import pytest

from vmnav.shared.recording import inspect, payload_digest
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import toy_config, toy_run


@pytest.fixture(scope="module")
def digests(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    out = {}
    for runner in ("inproc", "zenoh"):
        for i in range(2):
            path = tmp / f"{runner}-{i}.mcap"
            toy_run(runner, path, toy_config(seed=7))
            out[(runner, i)] = payload_digest(path)
    other = tmp / "inproc-seed8.mcap"
    toy_run("inproc", other, toy_config(seed=8))
    out["seed8"] = payload_digest(other)
    out["dir"] = tmp
    return out


def test_inproc_twice_is_identical(digests):
    assert digests[("inproc", 0)] == digests[("inproc", 1)]


def test_zenoh_twice_is_identical(digests):
    assert digests[("zenoh", 0)] == digests[("zenoh", 1)]


def test_zenoh_equals_inproc(digests):
    assert digests[("zenoh", 0)] == digests[("inproc", 0)]


def test_another_seed_gives_other_payloads(digests):
    assert digests["seed8"] != digests[("inproc", 0)]


def test_timing_topics_differ_but_are_excluded(digests):
    a, b = digests["dir"] / "zenoh-0.mcap", digests["dir"] / "zenoh-1.mcap"
    assert payload_digest(a, include_timing=True) != payload_digest(b, include_timing=True)


def test_recording_has_every_published_topic_and_the_metadata(digests):
    info = inspect(digests["dir"] / "zenoh-0.mcap")
    assert {c.topic for c in info.channels} == {
        "clock", "sim/truth", "sensors/dvl", "control/thrust", "control/setpoint",
        "mission/status", "toy-controller/timing"}
    rates = {c.topic: c.rate_hz for c in info.channels}
    assert rates["sim/truth"] == pytest.approx(50.0)
    assert rates["clock"] == pytest.approx(10.0)
    assert info.metadata["vmnav.run"]["seed"] == "7"
    assert info.metadata["vmnav.run"]["runner"] == "zenoh"
    assert '"seed":7' in info.metadata["vmnav.config"]["json"]
    assert info.metadata["vmnav.versions"]["eclipse-zenoh"] == "1.10.2"
    assert info.metadata["vmnav.git"]["revision"]


def test_the_toy_mission_ends_when_its_status_turns_terminal(tmp_path):
    result = toy_run("inproc", tmp_path / "r.mcap", toy_config(sim_s=120.0))
    assert result.stop_reason == "terminal"
    assert result.status.state == "reached"
    assert result.end_ns < 120e9


def test_six_services_run_under_zenoh(tmp_path):
    cfg = toy_config(sim_s=2.0)
    result = launch("bench", graph("bench"), cfg, "zenoh", tmp_path / "bench.mcap")
    assert result.ticks == 21
    blobs = {c.publisher: c.count for c in inspect(tmp_path / "bench.mcap").channels
             if c.topic == "bench/blob"}
    assert blobs == {"toy-load-1": 21, "toy-load-2": 21, "toy-load-3": 21}  # one per tick each
