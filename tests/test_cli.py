"""The command line as a user meets it: clear one-line errors, no tracebacks, useful output."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from vmnav.shared import __version__
from vmnav.shared.recording import payload_digest
from vmnav.shared.zenoh_runner import free_port

from .conftest import VMNAV, attached_demo, run_cli, toy_config, toy_run

REPO = Path(__file__).resolve().parents[1]


def _one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0]


def test_version():
    proc = run_cli("--version", check=True)
    assert proc.stdout.strip() == f"vmnav {__version__}"


def test_inspect_a_missing_file(tmp_path):
    _one_line_error(run_cli("inspect", str(tmp_path / "nope.mcap")), "no such file")


def test_inspect_a_file_that_is_not_mcap(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    _one_line_error(run_cli("inspect", str(bad)), "not an MCAP file")


def test_inspect_a_truncated_file(tmp_path):
    good = tmp_path / "good.mcap"
    toy_run("inproc", good, toy_config(sim_s=3.0))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _one_line_error(run_cli("inspect", str(cut)), "truncated")
    _one_line_error(run_cli("replay", str(cut)), "truncated")
    part = run_cli("inspect", str(cut), "--allow-truncated", "--json", check=True)
    assert json.loads(part.stdout)["truncated"] is True


def test_inspect_json_reports_topics_counts_rates_and_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    toy_run("inproc", path, toy_config(sim_s=3.0))
    info = json.loads(run_cli("inspect", str(path), "--json", check=True).stdout)
    truth = next(c for c in info["channels"] if c["topic"] == "sim/truth")
    assert truth["count"] == 151 and truth["rate_hz"] == pytest.approx(50.0)
    assert truth["schema"] == "vmnav.Truth" and truth["schema_encoding"] == "protobuf"
    assert info["duration_s"] == pytest.approx(3.0)
    assert info["metadata"]["vmnav.run"]["seed"] == "0"
    table = run_cli("inspect", str(path), check=True).stdout
    assert "sim/truth" in table and "vmnav.versions" in table


def test_digest_command_matches_the_library(tmp_path):
    path = tmp_path / "run.mcap"
    toy_run("inproc", path, toy_config(sim_s=2.0))
    assert run_cli("digest", str(path), check=True).stdout.strip() == payload_digest(path)


def test_unknown_service_is_a_clear_error():
    _one_line_error(run_cli("service", "sonar-magic"), "unknown service", "recorder")


def test_bad_runner_is_a_usage_error():
    proc = run_cli("demo", "--runner", "ros")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "zenoh" in proc.stderr


def test_bad_config_file_is_a_clear_error(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[run]\ntick_hz = -3\n")
    _one_line_error(run_cli("demo", "--runner", "inproc", "--config", str(cfg)), "run.tick_hz")


def test_a_service_with_no_run_to_join_says_so():
    proc = run_cli("service", "toy-plant", "--namespace", "nobody-home", "--connect",
                   f"tcp/127.0.0.1:{free_port()}", "--manifest-timeout", "2")
    _one_line_error(proc, "no run 'nobody-home'")


def test_demo_json_summary_is_the_last_line(tmp_path):
    proc = run_cli("demo", "--runner", "inproc", "--max-sim-time", "5", "--record",
                   str(tmp_path / "d.mcap"), "--json", check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["runner"] == "inproc" and summary["messages"] > 0
    assert summary["digest"] == payload_digest(tmp_path / "d.mcap")


def test_services_started_elsewhere_join_an_attached_launcher(tmp_path):
    """The compose.yaml topology without Docker: the launcher hosts a router from a Zenoh config
    file and starts nothing; three `vmnav service` processes join it."""
    record = attached_demo(tmp_path, "attached", [
        [*VMNAV, "service", name, "--namespace", "attached", "--connect", "{endpoint}"]
        for name in ("toy-plant", "toy-controller", "recorder")])
    alone = tmp_path / "alone.mcap"
    toy_run("inproc", alone, toy_config(sim_s=5.0))
    assert payload_digest(record) == payload_digest(alone)


def test_compose_file_is_valid():
    binary = shutil.which("docker-compose") or str(Path(sys.executable).parent / "docker-compose")
    proc = subprocess.run([binary, "-f", str(REPO / "compose.yaml"), "config", "--services"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert set(proc.stdout.split()) == {"zenoh", "launcher", "toy-plant", "toy-controller",
                                        "recorder"}
    proc = subprocess.run([binary, "-f", str(REPO / "compose.yaml"), "--profile", "mission",
                           "config", "--services"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    # a mission: one container per service of the mission graph, plus the router and launcher
    from vmnav.shared.wiring import graph

    assert set(graph("mission")) <= set(proc.stdout.split())
    assert {"zenoh", "mission-launcher"} <= set(proc.stdout.split())


def test_ctrl_c_on_the_launcher_stops_the_run_and_finishes_the_recording(tmp_path):
    import signal
    import time

    cfg = tmp_path / "far.toml"
    # small chunks: the file grows while the run goes, so the test can tell it is going
    cfg.write_text("[toy]\ntarget_xy_m = [100000.0, 0.0]\n[recorder]\nchunk_size_bytes = 4096\n")
    record = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen([*VMNAV, "demo", "--max-sim-time", "100000", "--config", str(cfg),
                             "--record", str(record)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240  # a loaded machine starts the services slowly
    while (not record.exists() or record.stat().st_size < 20_000) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert record.exists() and record.stat().st_size >= 20_000, "the run never got going"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    info = json.loads(run_cli("inspect", str(record), "--json", check=True).stdout)
    assert not info["truncated"] and info["messages"] > 100


def test_config_command_shows_values_units_and_sources(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[planner]\nalpha_per_m = 2.5\n")
    env = {"VMNAV_RUN__SEED": "7"}
    proc = subprocess.run([*VMNAV, "config", "--config", str(cfg), "--json"], capture_output=True,
                          text=True, timeout=60, env={**os.environ, **env})
    assert proc.returncode == 0, proc.stderr
    rows = {r["key"]: r for r in json.loads(proc.stdout)}
    assert rows["planner.alpha_per_m"] == {**rows["planner.alpha_per_m"], "value": 2.5,
                                           "unit": "1/m", "source": f"file {cfg}"}
    assert rows["run.seed"]["value"] == 7 and rows["run.seed"]["source"] == "env VMNAV_RUN__SEED"
    assert rows["planner.d_sd_m"]["source"] == "default" and rows["planner.d_sd_m"]["unit"] == "m"
    assert rows["sim.sonar.rate_hz"]["unit"] == "Hz"
    table = run_cli("config", "planner", check=True).stdout
    assert "planner.alpha_per_m" in table and "run.seed" not in table
    _one_line_error(run_cli("config", "nonsense"), "no config section or key")


def test_worlds_table_fits_80_columns_and_states_the_yaw_convention():
    env = dict(os.environ, COLUMNS="80")
    proc = subprocess.run([*VMNAV, "worlds"], capture_output=True, text=True, timeout=60,
                          env=env, check=True)
    assert "…" not in proc.stdout and max(len(ln) for ln in proc.stdout.splitlines()) <= 80
    assert "counter-clockwise from +x (east)" in proc.stdout
    assert "3: (228, 370)" in proc.stdout  # a goal's coordinates stay on one line


def test_inspect_table_does_not_cut_names_at_80_columns(tmp_path):
    path = tmp_path / "run.mcap"
    toy_run("inproc", path, toy_config(sim_s=2.0))
    env = dict(os.environ, COLUMNS="80")
    proc = subprocess.run([*VMNAV, "inspect", str(path)], capture_output=True, text=True,
                          timeout=60, env=env, check=True)
    assert "…" not in proc.stdout and "vmnav.versions" in proc.stdout


def test_license_and_citation_are_there_for_a_user_to_find():
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["license"] == "BSD-3-Clause"
    assert (REPO / "LICENSE").read_text().startswith("BSD 3-Clause License")
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load((REPO / "CITATION.cff").read_text())
    paper = cff["preferred-citation"]
    assert paper["title"] == "Real-Time Planning Under Uncertainty for AUVs Using Virtual Maps"
    assert [a["family-names"] for a in paper["authors"]][0] == "Collado-Gonzalez"
    assert cff["license"] == project["license"] and cff["version"] == project["version"]
    assert paper["title"] in (REPO / "README.md").read_text().replace("\n> ", " ")
