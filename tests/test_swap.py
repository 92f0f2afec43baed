"""Swapping a service: a test double for the planner (tests/doubles) in a mission under both
runners, a plugin found by name through its entry points (tests/plugins), a planner that joins a
Zenoh run from another process (`--external`), and the one-line errors of a bad swap."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vmnav.shared import topics
from vmnav.shared.config import load_config
from vmnav.shared.recording import iter_envelopes, payload_digest, read_metadata
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import VMNAV

REPO = Path(__file__).resolve().parents[1]
POOL = str(REPO / "tests" / "fixtures" / "pool.toml")
SITE = REPO / "tests" / "plugins" / "site"  # what a pip install of the plugin leaves
DOUBLE = "tests.doubles.planner:make"


def vmnav(*args: str, site: bool = False, timeout: float = 300,
          cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The real `vmnav`, able to import tests.doubles (and the installed plugin with `site`)."""
    return subprocess.run([*VMNAV, *args], capture_output=True, text=True, timeout=timeout,
                          env=_env(site), cwd=cwd)


def _env(site: bool = False) -> dict[str, str]:
    path = [str(SITE)] if site else []
    path += [str(REPO), os.environ.get("PYTHONPATH", "")]
    return dict(os.environ, COLUMNS="200", PYTHONPATH=os.pathsep.join(p for p in path if p))


def _summary(proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def prior(pool_prior) -> Path:
    return pool_prior


def mission_args(prior: Path, record: Path, *more: str) -> list[str]:
    return ["mission", POOL, "--goal", "2", "--prior", str(prior), "--record", str(record),
            "--max-sim-time", "200", "--json", *more]


@pytest.fixture(scope="module")
def inproc_swapped(prior, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("swapped") / "inproc.mcap"
    cfg = load_config(run={"max_sim_time_s": 200.0},
                      mission={"world": POOL, "route": "planner", "goal": 2, "prior": str(prior)},
                      services={"planner": DOUBLE})
    result = launch("mission", graph("mission"), cfg, "inproc", path)
    assert result.status is not None and result.status.state == "reached"
    return path


@pytest.fixture(scope="module")
def zenoh_swapped(prior, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("swapped") / "zenoh.mcap"
    summary = _summary(vmnav(*mission_args(prior, path, "--runner", "zenoh",
                                           "--swap", f"planner={DOUBLE}")))
    assert summary["reached"]
    assert summary["swaps"]["planner"] == DOUBLE  # the summary says what ran, too
    return path


def _chose_the_shortest(path: Path) -> None:
    replans = [e.decode() for e in iter_envelopes(path) if e.topic == topics.CANDIDATES]
    assert replans and all(c.strategy == "nearest" for c in replans)
    for c in replans:
        assert c.chosen == int(np.argmin([k.length_m for k in c.candidates]))
    assert any(len(c.candidates) > 1 for c in replans)  # offered revisits too: a real choice


def test_a_swapped_planner_steers_the_mission_and_is_recorded(inproc_swapped):
    _chose_the_shortest(inproc_swapped)
    swaps = read_metadata(inproc_swapped)["vmnav.swaps"]
    assert swaps == {"planner": DOUBLE, "planner.package": "unknown"}


def test_the_swap_reaches_the_zenoh_service_processes(zenoh_swapped, inproc_swapped):
    _chose_the_shortest(zenoh_swapped)
    meta = read_metadata(zenoh_swapped)
    assert meta["vmnav.swaps"]["planner"] == DOUBLE
    assert f"--swap planner={DOUBLE}" in meta["vmnav.run"]["command"]
    assert payload_digest(zenoh_swapped) == payload_digest(inproc_swapped)


def test_a_swap_from_the_config_file(prior, inproc_swapped, tmp_path):
    config = tmp_path / "swap.toml"
    config.write_text(f'[services]\nplanner = "{DOUBLE}"\n')
    rows = json.loads(vmnav("config", "services", "--config", str(config), "--json").stdout)
    assert {"key": "services.planner", "value": DOUBLE} in [
        {k: r[k] for k in ("key", "value")} for r in rows]
    out = tmp_path / "m.mcap"
    cfg = load_config(config, run={"max_sim_time_s": 200.0},
                      mission={"world": POOL, "route": "planner", "goal": 2, "prior": str(prior)})
    launch("mission", graph("mission"), cfg, "inproc", out)
    assert read_metadata(out)["vmnav.swaps"]["planner"] == DOUBLE
    assert payload_digest(out) == payload_digest(inproc_swapped)


def test_an_installed_plugin_is_found_by_name(prior, inproc_swapped, tmp_path):
    listed = json.loads(vmnav("services", "--json", site=True).stdout)
    package = "vmnav-test-plugin 0.1.0"
    assert {"name": "nearest-planner", "factory": "vmnav_test_plugin:make_planner",
            "package": package} in listed["installed_services"]
    assert [s["name"] for s in listed["installed_strategies"]] == ["nearest"]
    assert "planner" in [s["name"] for s in listed["services"]]
    assert not json.loads(vmnav("services", "--json").stdout)["installed_strategies"]
    table = vmnav("services", site=True).stdout
    assert "nearest-planner" in table and package in table
    # the plugin's strategy in the built-in planner, and the plugin's own planner service
    by_strategy, by_service = tmp_path / "strategy.mcap", tmp_path / "service.mcap"
    summary = _summary(vmnav(*mission_args(prior, by_strategy, "--runner", "inproc",
                                           "--planner", "nearest"), site=True))
    assert summary["planner"] == "nearest"
    meta = read_metadata(by_strategy)["vmnav.swaps"]
    assert meta["planner.strategy"] == "nearest (vmnav_test_plugin:make_strategy)"
    assert meta["planner.strategy.package"] == package
    _summary(vmnav(*mission_args(prior, by_service, "--runner", "inproc",
                                 "--swap", "planner=nearest-planner"), site=True))
    meta = read_metadata(by_service)["vmnav.swaps"]
    assert meta == {"planner": "nearest-planner (vmnav_test_plugin:make_planner)",
                    "planner.package": package}
    # the same choices as the test double's: it scores as the double does
    assert payload_digest(by_strategy) == payload_digest(by_service) == payload_digest(
        inproc_swapped)
    unknown = vmnav(*mission_args(prior, tmp_path / "x.mcap", "--planner", "nearest"))
    assert unknown.returncode == 2
    assert ("choose one of vm, vm-rel, vm-heading, vm-heading-rel, vm-rel-search, "
            "vm-heading-rel-search, sd, em") in " ".join(unknown.stderr.split())


def test_an_external_planner_joins_the_run(prior, zenoh_swapped, tmp_path):
    out = tmp_path / "external.mcap"
    run_id = f"external-{os.getpid()}"
    launcher = subprocess.Popen(
        [*VMNAV, *mission_args(prior, out, "--runner", "zenoh", "--swap", f"planner={DOUBLE}",
                               "--external", "planner", "--run-id", run_id)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        assert launcher.stderr is not None
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = launcher.stderr.readline()
            lines.append(line)
            if "waiting for planner to join" in line or not line:
                break
        said = lines[-1]
        assert f"vmnav service planner --namespace {run_id} --connect tcp/" in said, lines
        command = said.split("`")[1].split()
        assert command[:2] == ["vmnav", "service"]
        joined = subprocess.run([sys.executable, "-m", "vmnav.cli", *command[1:]],
                                capture_output=True, text=True, timeout=300, env=_env())
        assert joined.returncode == 0, joined.stderr
        stdout, stderr = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.communicate()
    assert launcher.returncode == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["reached"]
    assert payload_digest(out) == payload_digest(zenoh_swapped)


def _one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize("args,needles", [
    (["--swap", "sonar=tests.doubles.planner:make"],
     ["unknown service", "known services:", "planner", "slam"]),
    (["--swap", "planner"], ["NAME=module:factory"]),
    (["--swap", "planner=tests.doubles.broken:make"],
     ["'tests.doubles.broken' does not import", "vmnav_no_such_dependency"]),
    (["--swap", "planner=tests.doubles.planner:nope"], ["has no 'nope'"]),
    (["--swap", "planner=no-such-plugin"], ["vmnav.services entry point"]),
    (["--swap", "planner=tests.doubles.bad:not_a_service"], ["returned dict, not a Service"]),
    (["--swap", "planner=tests.doubles.bad:chatty"],
     ["publishes planner/chatter", "no other service of the run expects"]),
    (["--external", "planner", "--runner", "inproc"], ["--runner zenoh"]),
    (["--external", "mapper-2", "--runner", "zenoh"], ["unknown service"]),
], ids=["unknown-service", "syntax", "import", "missing-factory", "unknown-plugin",
        "not-a-service", "unexpected-topic", "external-inproc", "external-unknown"])
def test_a_bad_swap_is_one_line(prior, tmp_path, args, needles):
    out = tmp_path / "m.mcap"
    _one_line_error(vmnav(*mission_args(prior, out, "--runner", "inproc", *args)), *needles)
    assert not out.exists()


def test_a_swap_of_a_service_the_run_lacks(tmp_path):
    _one_line_error(vmnav("drive", POOL, "--runner", "inproc", "--record", str(tmp_path / "d"),
                          "--swap", f"planner={DOUBLE}"),
                    "this run has no service 'planner'", "sim, mission, control, recorder")
    config = tmp_path / "bad.toml"
    config.write_text('[services]\nsonar = "x:y"\n')
    _one_line_error(vmnav("drive", POOL, "--runner", "inproc", "--record", str(tmp_path / "d"),
                          "--config", str(config)), "[services] 'sonar': unknown service")


def test_an_external_service_that_never_joins(tmp_path):
    env = dict(_env(), VMNAV_RUN__STARTUP_TIMEOUT_S="3")
    proc = subprocess.run([*VMNAV, "drive", POOL, "--runner", "zenoh", "--external", "control",
                           "--record", str(tmp_path / "d.mcap"), "--max-sim-time", "5"],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "waiting for control to join (up to 3 s): run `vmnav service control" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "error: control did not join within 3 s")


def test_an_experiment_takes_an_installed_strategy_by_name(monkeypatch):
    from vmnav.shared.experiment import ExperimentError, check_planners

    with pytest.raises(ExperimentError, match="unknown planner nearest"):
        check_planners(["vm", "nearest"])
    monkeypatch.syspath_prepend(str(SITE))  # the plugin's package and its entry points
    check_planners(["vm", "nearest"])
