"""Two runners, one behaviour: the same seed gives the same recorded payloads, twice under each
runner and across them; a different seed does not."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import psutil
import pytest

from vmnav.shared.errors import RunError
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
    # the services forked from one server (the default), and as a fresh interpreter each
    forked = tmp / "zenoh-forked.mcap"
    toy_run("zenoh", forked, _forked(toy_config(seed=7)))
    out["forked"] = payload_digest(forked)
    fresh = tmp / "zenoh-fresh.mcap"
    toy_run("zenoh", fresh, toy_config(seed=7).with_overrides(zenoh={"fork_server": False}))
    out["fresh"] = payload_digest(fresh)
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


def _forked(cfg):
    return cfg.with_overrides(zenoh={"fork_server": True})


def test_forked_services_run_as_fresh_interpreters_do(digests):
    assert digests["forked"] == digests["fresh"] == digests[("zenoh", 0)]


def test_forked_services_that_do_not_come_up_in_time_start_again_as_fresh_interpreters(
        tmp_path, digests, capfd):
    """A fork server that forks services which then do not all come up (seen once in four test
    runs, unexplained) costs `zenoh.fork_startup_timeout_s`, not the run: the launcher stops
    them and the server, and starts a fresh interpreter per service. Forced here by a time
    limit that no forked service can meet."""
    from multiprocessing import forkserver

    cfg = toy_config(seed=7).with_overrides(zenoh={"fork_server": True,
                                                   "fork_startup_timeout_s": 0.01})
    parents: dict[str, int] = {}

    def on_tick(t_ns, status):
        if not parents:
            for p in psutil.Process().children(recursive=True):
                words = " ".join(p.cmdline()).split()
                if "vmnav.shared.zenoh_service" in words:
                    parents[words[words.index("service") + 1]] = p.ppid()

    result = toy_run("zenoh", tmp_path / "r.mcap", cfg, on_tick=on_tick)
    assert result.stop_reason == "time-limit" and result.ticks > 0
    assert "the forked services did not come up" in capfd.readouterr().err
    # fresh interpreters, started by the launcher itself; the server is gone, and the run is
    # the one every other runner gives
    assert set(parents) == set(graph("toy")) and set(parents.values()) == {os.getpid()}
    assert forkserver._forkserver._forkserver_pid is None
    assert payload_digest(tmp_path / "r.mcap") == digests[("inproc", 0)]


def test_services_are_forked_from_one_server_and_named_in_the_process_list(tmp_path):
    parents: dict[str, int] = {}

    def on_tick(t_ns, status):
        if not parents and t_ns >= 1_000_000_000:
            for p in psutil.Process().children(recursive=True):
                words = " ".join(p.cmdline()).split()
                if words[:2] == ["vmnav", "service"]:
                    parents[words[2]] = p.ppid()

    toy_run("zenoh", tmp_path / "r.mcap", _forked(toy_config(sim_s=3.0)), on_tick=on_tick)
    assert set(parents) == set(graph("toy"))
    (server,) = set(parents.values())  # one server forked them all, and it is not the launcher
    assert server != os.getpid()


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


def test_both_runners_end_a_run_on_the_same_tick(tmp_path):
    """Over Zenoh the clock master decides the end from done messages; in process one loop does:
    the same rule, the same last tick, the same status."""
    results = {r: toy_run(r, tmp_path / f"{r}.mcap", toy_config(sim_s=120.0))
               for r in ("inproc", "zenoh")}
    a, b = results["inproc"], results["zenoh"]
    assert a.stop_reason == b.stop_reason == "terminal"
    assert (a.ticks, a.end_ns) == (b.ticks, b.end_ns)
    assert a.status == b.status
    limited = toy_run("zenoh", tmp_path / "limit.mcap", toy_config(sim_s=3.0))
    assert limited.stop_reason == "time-limit" and limited.ticks == 31
    assert limited.end_ns == 3_000_000_000


def test_a_stalled_service_stops_the_zenoh_run_naming_it(tmp_path):
    """SIGSTOP freezes the controller without ending it: no service may step past it, and the
    launcher says whom the run waits for. SIGCONT later lets it take the stop and exit."""
    cfg = toy_config(sim_s=600.0, target_xy_m=(1e6, 0.0)).with_overrides(
        run={"stall_timeout_s": 3.0})
    ticks = []

    def on_tick(t_ns, status):
        ticks.append(t_ns)
        if len(ticks) == 50:
            victim = next(p for p in psutil.Process().children(recursive=True)
                          if "service toy-controller " in " ".join(p.cmdline()) + " ")
            victim.suspend()
            threading.Timer(6.0, victim.resume).start()

    with pytest.raises(RunError, match=r"run stalled: no progress for 3 s while waiting for "
                                       r"services toy-controller$"):
        toy_run("zenoh", tmp_path / "r.mcap", cfg, on_tick=on_tick)


def test_an_observer_outside_the_run_hears_every_data_topic(tmp_path):
    """Inside a Zenoh run a step travels as one sample to its consumers; whoever subscribes to
    the data topics' own keys (`vmnav record`, a bridge) still gets every message on them."""
    from vmnav.shared.bus import decode_batch
    from vmnav.shared.zenoh_runner import free_port, open_session, session_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(session_config("router", [endpoint]))
    seen: list[tuple[str, str]] = []
    prefix = len("vmnav/observed-run/")

    def on_sample(s):
        topic = str(s.key_expr)[prefix:]
        for env in decode_batch(topic, s.payload.to_bytes(), s.attachment.to_bytes()):
            seen.append((env.publisher, env.topic))

    sub = router.declare_subscriber("vmnav/observed-run/**", on_sample)
    try:
        cfg = toy_config(sim_s=3.0).with_overrides(zenoh={"router_endpoint": endpoint})
        launch("toy", graph("toy"), cfg, "zenoh", tmp_path / "r.mcap", run_id="observed-run")
        time.sleep(0.5)  # the last samples on their way
    finally:
        sub.undeclare()
        router.close()
    recorded = {(c.publisher, c.topic): c.count for c in inspect(tmp_path / "r.mcap").channels}
    observed = {pair: seen.count(pair) for pair in set(seen)}
    assert observed == recorded and recorded[("toy-plant", "sim/truth")] > 100


def test_forked_services_work_in_the_launchers_directory_of_the_moment(tmp_path, monkeypatch):
    """The fork server keeps the directory it was started in; a service must not: relative
    paths in its config are the launcher's, whichever run of this process started the server."""
    toy_run("zenoh", tmp_path / "first.mcap", _forked(toy_config(sim_s=1.0)))  # server is up
    later = tmp_path / "later"
    later.mkdir()
    monkeypatch.chdir(later)
    cwds: dict[str, str] = {}

    def on_tick(t_ns, status):
        if not cwds:
            for p in psutil.Process().children(recursive=True):
                words = " ".join(p.cmdline()).split()
                if words[:2] == ["vmnav", "service"]:
                    cwds[words[2]] = p.cwd()

    toy_run("zenoh", Path("rel.mcap"), _forked(toy_config(sim_s=1.0)), on_tick=on_tick)
    assert (later / "rel.mcap").exists()
    assert cwds and set(cwds.values()) == {str(later)}


def test_a_fork_server_that_died_is_started_again(tmp_path):
    from multiprocessing import forkserver

    toy_run("zenoh", tmp_path / "a.mcap", _forked(toy_config(sim_s=1.0)))
    pid = forkserver._forkserver._forkserver_pid
    os.kill(pid, 9)
    deadline = time.monotonic() + 5.0  # dead, not reaped: multiprocessing reaps its own child
    while psutil.Process(pid).status() != psutil.STATUS_ZOMBIE and time.monotonic() < deadline:
        time.sleep(0.05)
    toy_run("zenoh", tmp_path / "b.mcap", _forked(toy_config(sim_s=1.0)))
    again = forkserver._forkserver._forkserver_pid
    assert again not in (None, pid)
    # started under the services' settings again, not the launcher's environment as it is
    assert "ZENOH_RUNTIME" in psutil.Process(again).environ()
    assert inspect(tmp_path / "b.mcap").channels


def test_the_git_revision_is_the_one_the_process_started_with(monkeypatch):
    """A long-running process (an experiment's Dask worker) records the revision its code came
    from, not a commit made while it ran."""
    import subprocess

    from vmnav.shared import runs

    heads = iter(["a" * 40, "b" * 40])

    def fake_git(args, **kwargs):
        out = next(heads) if "rev-parse" in args else ""
        return subprocess.CompletedProcess(args, 0, stdout=out + "\n", stderr="")

    runs.git_revision.cache_clear()
    monkeypatch.setattr(runs.subprocess, "run", fake_git)
    try:
        assert runs.git_revision() == "a" * 40
        assert runs.git_revision() == "a" * 40  # HEAD moved to b...: still a
    finally:
        runs.git_revision.cache_clear()
