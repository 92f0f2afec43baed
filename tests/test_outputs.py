"""The files commands write: never one they were not told to write, a one-line error for a path
that cannot be written (before any work starts), and strict JSON from short runs."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import pytest

from vmnav.shared.recording import read_metadata

from .conftest import run_cli

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")


def _one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


def _strict(text: str) -> object:
    def no_constant(name: str) -> object:
        raise AssertionError(f"{name} is not JSON")

    return json.loads(text, parse_constant=no_constant)


@pytest.fixture(scope="module")
def mission_dir(tmp_path_factory) -> Path:
    """`vmnav mission` with every default in a fresh directory: it explores the pool first,
    then plans to goal 2."""
    cwd = tmp_path_factory.mktemp("first-hour")
    proc = run_cli("mission", POOL, "--goal", "2", "--runner", "inproc", timeout=600, cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return cwd


def test_a_mission_says_where_it_writes_before_it_starts(mission_dir):
    rec = mission_dir / "recordings"
    assert {"explore-pool-0.mcap", "mission-pool-2-vm-0.mcap",
            "mission-pool-2-vm-0.png"} <= set(_digests(rec))
    # the exploration a mission ran first records the command that makes it by itself
    command = read_metadata(rec / "explore-pool-0.mcap")["vmnav.run"]["command"]
    assert command.startswith(f"vmnav explore {POOL} --seed 0 --record recordings/explore-pool-0")


def test_no_command_overwrites_a_file_it_was_not_told_to_write(mission_dir):
    rec = mission_dir / "recordings"
    mission = "recordings/mission-pool-2-vm-0.mcap"
    before = _digests(rec)
    plot = run_cli("plot", mission, check=True, cwd=mission_dir)
    assert "mission-pool-2-vm-0.plot.png" in plot.stderr
    vmap = run_cli("vmap", "recordings/explore-pool-0.mcap", check=True, cwd=mission_dir)
    assert "explore-pool-0.vmap.png" in vmap.stderr
    after = _digests(rec)
    assert {k: after[k] for k in before} == before  # the mission's PNG and recordings untouched
    assert {"mission-pool-2-vm-0.plot.png", "explore-pool-0.vmap.mcap",
            "explore-pool-0.vmap.png"} <= set(after)
    # run again with the defaults: every default output exists now, and none is replaced
    for args in (("plot", mission), ("vmap", "recordings/explore-pool-0.mcap"),
                 ("mission", POOL, "--goal", "2", "--runner", "inproc"),
                 ("explore", POOL, "--runner", "inproc")):
        _one_line_error(run_cli(*args, cwd=mission_dir), "exists", "--force")
    assert _digests(rec) == after
    # --force replaces a default output; naming the file replaces it too
    run_cli("plot", mission, "--force", check=True, cwd=mission_dir)
    run_cli("plot", mission, "--out", "recordings/mission-pool-2-vm-0.plot.png", check=True,
            cwd=mission_dir)
    # a file a command reads is never the one it writes
    _one_line_error(run_cli("vmap", "recordings/explore-pool-0.mcap", "--out",
                            "recordings/explore-pool-0.mcap", cwd=mission_dir), "input file")


def test_the_vmap_of_an_exploration_carries_its_own_run_metadata(mission_dir):
    rec = mission_dir / "recordings"
    out = rec / "own-meta.vmap.mcap"
    run_cli("vmap", "recordings/explore-pool-0.mcap", "--out", str(out), check=True,
            cwd=mission_dir)
    meta, source = read_metadata(out), read_metadata(rec / "explore-pool-0.mcap")
    assert meta["vmnav.run"]["command"].startswith("vmnav vmap ")
    assert meta["vmnav.run"]["run_id"] != source["vmnav.run"]["run_id"]
    assert meta["vmnav.source"]["run_id"] == source["vmnav.run"]["run_id"]


def test_every_command_that_writes_fails_on_an_unwritable_path_before_it_starts(mission_dir,
                                                                               tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    bad = blocker / "x.mcap"
    mission = str(mission_dir / "recordings" / "mission-pool-2-vm-0.mcap")
    prior = str(mission_dir / "recordings" / "explore-pool-0.mcap")
    commands = {
        "demo": ("demo", "--runner", "inproc", "--record", str(bad)),
        "drive": ("drive", POOL, "--runner", "inproc", "--record", str(bad)),
        "explore": ("explore", POOL, "--runner", "inproc", "--out", str(bad)),
        "mission": ("mission", POOL, "--prior", prior, "--runner", "inproc", "--record",
                    str(bad)),
        "replan": ("replan", mission, "--out", str(bad)),
        "vmap --out": ("vmap", prior, "--out", str(bad)),
        "vmap --png": ("vmap", prior, "--out", str(tmp_path / "v.mcap"), "--png",
                       str(blocker / "v.png")),
        "plot": ("plot", mission, "--out", str(blocker / "x.png")),
        "record": ("record", "--namespace", "nobody", "--out", str(bad)),
    }
    for name, args in commands.items():
        line = _one_line_error(run_cli(*args, timeout=60), "cannot write", "a-file is not a "
                               "directory")
        assert str(blocker) in line, name
    assert not (tmp_path / "v.mcap").exists()  # vmap wrote nothing: the check came first
    # the default paths, in a directory where `recordings` is a file
    (tmp_path / "recordings").write_text("not a directory")
    for args in (("demo", "--runner", "inproc"), ("drive", POOL, "--runner", "inproc"),
                 ("explore", POOL, "--runner", "inproc"), ("mission", POOL, "--runner",
                                                          "inproc"),
                 ("bench", "mapper", "--world", POOL), ("bench", "planner", "--world", POOL),
                 ("bench", "slam", "--world", POOL)):
        _one_line_error(run_cli(*args, timeout=60, cwd=tmp_path), "cannot write recordings/")
    # a directory where a file should go
    _one_line_error(run_cli("plot", mission, "--out", str(tmp_path)), "is a directory")


def test_an_output_in_a_missing_directory_is_written_there(mission_dir, tmp_path):
    out = tmp_path / "missing-dir" / "x.png"
    run_cli("plot", str(mission_dir / "recordings" / "mission-pool-2-vm-0.mcap"), "--out",
            str(out), check=True)
    assert out.stat().st_size > 10_000


def test_json_of_short_runs_is_strict(tmp_path):
    drive = run_cli("drive", POOL, "--runner", "inproc", "--max-sim-time", "30", "--record",
                    str(tmp_path / "d.mcap"), "--json", check=True)
    summary = _strict(drive.stdout.strip().splitlines()[-1])
    assert summary["distance_m"] < 100 and summary["dead_reckoning_error_at_100m_m"] is None
    assert "did not reach 100 m" in drive.stderr and "nan" not in drive.stderr
    explore = run_cli("explore", POOL, "--runner", "inproc", "--max-sim-time", "3", "--record",
                      str(tmp_path / "e.mcap"), "--json", check=True)
    _strict(explore.stdout.strip().splitlines()[-1])
    for args in (("worlds", "--json"), ("config", "--json"),
                 ("inspect", str(tmp_path / "d.mcap"), "--json")):
        _strict(run_cli(*args, check=True).stdout)


def test_with_json_stdout_is_one_strict_json_document(mission_dir, tmp_path):
    mission = str(mission_dir / "recordings" / "mission-pool-2-vm-0.mcap")
    prior = str(mission_dir / "recordings" / "explore-pool-0.mcap")
    replan = run_cli("replan", mission, "--out", str(tmp_path / "r.mcap"), "--json", timeout=300,
                     check=True)
    assert _strict(replan.stdout)["identical"] is True
    short = run_cli("mission", POOL, "--prior", prior, "--runner", "inproc", "--max-sim-time",
                    "3", "--record", str(tmp_path / "m.mcap"), "--json", timeout=300)
    assert short.returncode == 1  # out of time
    summary = _strict(short.stdout)
    assert summary["reached"] is False and "time limit" in summary["reason"]
