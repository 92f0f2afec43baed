"""`vmnav experiment` on the fixture world: a tiny grid on a real LocalCluster, grown and resumed,
its numbers against `vmnav explore --json` / `vmnav mission --json`, its report, its errors, and
(slow) a real `dask scheduler` with two `dask worker` processes, one killed mid-trial, and
Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from vmnav.shared.experiment import (
    ROW_NUMBERS,
    WorldRef,
    cached_file,
    read_series,
    read_trials,
)
from vmnav.shared.experiment_report import ReportParams, mean_curve, paired_ratio, summary_table

from .conftest import run_cli

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")
GRID = ["--envs", POOL, "--goals", "2", "--planners", "vm,sd", "--max-sim-time", "200",
        "--explore-sim-time", "90"]
WALL_CLOCK = ("utility_ms_mean", "astar_ms_mean")  # wall times: they differ from run to run


def last_json(proc: subprocess.CompletedProcess) -> dict:
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def experiment(tmp_path_factory) -> tuple[Path, list[dict]]:
    """A 1-seed grid, then the same grid grown to 2 seeds (the prior is reused), then the same
    command again (nothing to run)."""
    out = tmp_path_factory.mktemp("exp") / "out"
    runs = []
    for trials in ("1", "2"):
        proc = run_cli("experiment", "run", str(out), *GRID, "--trials", trials, "--workers", "2",
                       timeout=600, check=True)
        runs.append({**last_json(proc), "stderr": proc.stderr,
                     "prior_mtime": (out / "priors" / "explore-pool-0.mcap").stat().st_mtime_ns})
    return out, runs


def test_experiment_writes_one_row_per_trial_and_grows_reusing_its_prior(experiment):
    out, (first, second) = experiment
    assert (first["run"], first["skipped"], first["workers"]) == (2, 0, 2)
    assert (second["run"], second["skipped"]) == (2, 2)
    assert "prior pool seed 0" in first["stderr"] and "prior pool" not in second["stderr"]
    assert first["prior_mtime"] == second["prior_mtime"]
    # not a terminal: a line per finished trial says how far the run is
    lines = [ln for ln in first["stderr"].splitlines() if ln.startswith("trial ")]
    assert [ln.split()[1] for ln in lines] == ["1/2", "2/2"]
    assert all("reached, " in ln and "min left" in ln for ln in lines)
    trials = read_trials(out)
    assert sorted(trials.key) == ["pool-g2-sd-p0-s0", "pool-g2-sd-p0-s1", "pool-g2-vm-p0-s0",
                                  "pool-g2-vm-p0-s1"]
    assert trials.reached.all() and (trials.state == "reached").all()
    assert (trials.replans == trials.utility_ms.map(len)).all()
    assert set(trials.git) == {trials.git[0]} and trials.vmnav[0]
    assert (trials.omp_num_threads == "1").all()  # single-threaded workers
    series = read_series(out)
    for key, g in series.groupby("key"):
        row = trials[trials.key == key].iloc[0]
        assert len(g) > 100 and np.all(np.diff(g.distance_m) >= 0)
        assert g.uncertainty.mean() == pytest.approx(row.uncertainty_mean, rel=1e-12)
        assert np.sqrt(np.mean(g.error_m**2)) == pytest.approx(row.rmse_m, rel=1e-12)
    # two seeds of one planner are two different missions
    vm = trials[trials.planner == "vm"].sort_values("seed")
    assert vm.uncertainty_mean.iloc[0] != vm.uncertainty_mean.iloc[1]
    assert not list(out.rglob(".*.tmp-*"))


def test_a_second_run_of_the_same_command_runs_nothing(experiment):
    out, _ = experiment
    before = {p: p.stat().st_mtime_ns for p in (out / "trials").iterdir()}
    proc = run_cli("experiment", "run", str(out), *GRID, "--trials", "2", check=True)
    assert "all 4 trials are in" in proc.stderr
    assert {p: p.stat().st_mtime_ns for p in (out / "trials").iterdir()} == before


def test_experiment_numbers_equal_those_of_explore_and_mission(experiment, tmp_path):
    out, _ = experiment
    prior = tmp_path / "explore.mcap"
    proc = run_cli("explore", POOL, "--seed", "0", "--max-sim-time", "90", "--runner", "inproc",
                   "--out", str(prior), "--json", timeout=300, check=True)
    explored = last_json(proc)
    stored = json.loads((out / "priors" / "explore-pool-0.json").read_text())
    for key in ("state", "sim_time_s", "keyframes", "icp_factors", "loops_accepted",
                "slam_rmse_m", "graph_rmse_m", "mean_nees", "graph_ate_m",
                "dead_reckoning_ate_m", "anchor_heading_error_deg", "anchor_floor_m"):
        assert stored[key] == explored[key], key
    trials = read_trials(out).set_index("key")
    for planner, seed in (("vm", 1),):  # a seed of the grown grid; one mission keeps it short
        proc = run_cli("mission", POOL, "--goal", "2", "--planner", planner, "--seed", str(seed),
                       "--prior", str(prior), "--runner", "inproc", "--max-sim-time", "200",
                       "--record", str(tmp_path / f"{planner}.mcap"), "--json", timeout=300,
                       check=True)
        mission = last_json(proc)
        row = trials.loc[f"pool-g2-{planner}-p0-s{seed}"]
        for key in ("state", "reached", "reason", *ROW_NUMBERS):
            if isinstance(mission[key], float):  # printed with 4 decimals; rows keep them all
                if key not in WALL_CLOCK:
                    assert row[key] == pytest.approx(mission[key], abs=5e-5, rel=0), key
            else:
                assert row[key] == mission[key], key


def test_report_draws_figures_and_tables_from_the_tables(experiment, tmp_path):
    out, _ = experiment
    dest = tmp_path / "report"
    proc = run_cli("experiment", "report", str(out), "--out", str(dest), timeout=120, check=True)
    written = {Path(line).name for line in proc.stdout.split()}
    for name in ("curves-pool.png", "curves-pool.svg", "vmap-pool-0.png", "vmap-pool-0.svg",
                 "table1.md", "table1.csv", "summary.md", "summary.csv", "priors.md", "priors.csv"):
        assert name in written and (dest / name).stat().st_size > 100, name
    assert (dest / "curves-pool.svg").read_text().lstrip().startswith("<?xml")
    trials = read_trials(out)
    table1 = pd.read_csv(dest / "table1.csv")
    assert sorted(table1.planner) == ["sd", "vm"]
    for _, r in table1.iterrows():
        mine = trials[trials.planner == r.planner]
        times = np.concatenate(list(mine.utility_ms))
        assert r.replans == mine.replans.sum() == len(times)
        assert r.utility_ms_mean == pytest.approx(times.mean())
    assert "| vm |" in (dest / "table1.md").read_text()
    summary = pd.read_csv(dest / "summary.csv")
    assert list(summary.pair) == ["vm/sd"] and summary.pairs[0] == 2
    # the prior's SLAM figures, raw and after the rigid fit, as its exploration reported them
    priors = pd.read_csv(dest / "priors.csv")
    stored = json.loads((out / "priors" / "explore-pool-0.json").read_text())
    assert list(priors.env) == ["pool"] and list(priors.seed) == [0]
    for key in ("graph_rmse_m", "graph_ate_m", "dead_reckoning_ate_m", "anchor_floor_m"):
        assert priors[key][0] == pytest.approx(stored[key]), key
    assert priors.dr_over_graph_ate[0] == pytest.approx(
        stored["dead_reckoning_ate_m"] / stored["graph_ate_m"])
    # and what its virtual map knows well: the observed cells (below the prior's log det of
    # 4 log 3) with log det <= 0
    logdet = pq.read_table(out / "priors" / "explore-pool-0.vmap.parquet")["logdet"].to_numpy()
    observed = logdet[logdet < 4 * np.log(3.0) - 1e-6]
    assert priors.vm_observed_cells[0] == len(observed) > 0
    assert priors.vm_share_logdet_le0[0] == pytest.approx((observed <= 0).mean())
    vm, sd = (trials[trials.planner == p].sort_values("seed") for p in ("vm", "sd"))
    assert summary.uncertainty_mean_ratio[0] == pytest.approx(
        vm.uncertainty_mean.mean() / sd.uncertainty_mean.mean())
    assert summary.rmse_m_lo[0] <= summary.rmse_m_ratio[0] <= summary.rmse_m_hi[0]
    assert summary.distance_m_ratio[0] == pytest.approx(vm.distance_m.mean() / sd.distance_m.mean())
    assert "vm/sd" in proc.stderr


def _one_line_error(proc: subprocess.CompletedProcess, text: str) -> None:
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and text in lines[0], proc.stderr


def test_bad_input_is_a_one_line_error(experiment, tmp_path):
    out, _ = experiment
    fresh = str(tmp_path / "fresh")
    _one_line_error(run_cli("experiment", "run", fresh, "--envs", "atlantis"),
                    "unknown env 'atlantis'")
    _one_line_error(run_cli("experiment", "run", fresh, "--envs", POOL, "--planners", "vm,zz"),
                    "unknown planner zz; the planner knows vm, vm-rel, vm-heading, "
                    "vm-heading-rel, vm-rel-search, vm-heading-rel-search, sd, em")
    _one_line_error(run_cli("experiment", "run", str(out), *GRID[:-4], "--max-sim-time", "150",
                            "--explore-sim-time", "90"),
                    "holds another experiment (its mission_sim_s differ)")
    config = tmp_path / "c.toml"
    config.write_text("[planner]\nalpha_per_m = 2.0\n")
    _one_line_error(run_cli("experiment", "run", str(out), *GRID, "--config", str(config)),
                    "holds another experiment (its config.planner.alpha_per_m differ)")
    # how Zenoh starts services decides no trial (trials run in-process): the same grid
    zenoh = tmp_path / "z.toml"
    zenoh.write_text("[zenoh]\nfork_server = false\n")
    proc = run_cli("experiment", "run", str(out), *GRID, "--trials", "2", "--config",
                   str(zenoh))  # every trial done: nothing to run
    assert proc.returncode == 0 and "nothing to run" in proc.stderr, proc.stderr
    _one_line_error(run_cli("experiment", "run", fresh, *GRID, "--scheduler",
                            "tcp://127.0.0.1:9", "--connect-timeout", "1"),
                    "cannot reach the Dask scheduler at tcp://127.0.0.1:9")
    _one_line_error(run_cli("experiment", "report", str(tmp_path)), "not an experiment's")


def test_paired_bootstrap_interval_is_seeded_and_brackets_the_ratio():
    rng = np.random.default_rng(1)
    base = rng.uniform(1.0, 2.0, 40)  # seed-to-seed variation both planners share
    num, den = 0.8 * base + rng.normal(0, 0.01, 40), base
    params = ReportParams()
    r, lo, hi = paired_ratio(num, den, params, "t")
    assert r == pytest.approx(num.mean() / den.mean())
    assert lo < r < hi and hi - lo < 0.02  # paired: the shared variation cancels
    assert (r, lo, hi) == paired_ratio(num, den, params, "t")
    unpaired = paired_ratio(num, rng.permutation(den), params, "t")
    assert unpaired[2] - unpaired[1] > 0  # still an interval
    assert math.isnan(paired_ratio(num[:1], den[:1], params, "t")[1])


def test_summary_pairs_trials_by_seed_and_skips_the_unreached():
    rows = []
    for seed in range(4):
        for planner, u in (("vm", 1.0), ("sd", 2.0)):
            rows.append({"env": "e", "goal": 1, "planner": planner, "seed": seed,
                         "prior_seed": 0, "reached": not (planner == "sd" and seed == 3),
                         "uncertainty_mean": u + seed, "uncertainty_final": 2 * u,
                         "rmse_m": 1.0, "distance_m": 100.0 * u + (seed == 3) * 1e6})
    s = summary_table(pd.DataFrame(rows)).iloc[0]
    assert s.pairs == 3 and s.uncertainty_mean_ratio == pytest.approx(2.0 / 3.0)
    assert s.rmse_m_ratio == 1.0 and s.rmse_m_lo == s.rmse_m_hi == 1.0
    # the final uncertainty and the distance as well, over the same pairs (seed 3 left out)
    assert s.uncertainty_final_ratio == pytest.approx(0.5)
    assert s.distance_m_ratio == pytest.approx(0.5)


def test_mean_curve_averages_where_enough_trials_got_that_far():
    series = pd.DataFrame({"key": ["a"] * 3 + ["b"] * 2,
                           "distance_m": [0.0, 5.0, 10.0, 0.0, 4.0],
                           "error_m": [0.0, 1.0, 2.0, 0.0, 2.0]})
    d, mean, sigma, n = mean_curve(series, "error_m", ReportParams(min_share=1.0))
    assert n == 2 and d[-1] == 4.0
    assert mean[2] == pytest.approx((0.4 + 1.0) / 2) and sigma[0] == 0.0


def test_workers_get_worlds_and_priors_as_bytes(tmp_path):
    world = tmp_path / "pool.toml"
    world.write_text(Path(POOL).read_text())
    ref = WorldRef("pool", world.read_text())
    world.unlink()  # a worker on another machine never sees the client's file
    again = Path(ref.materialise())
    assert again.name == "pool.toml" and again.read_text() == Path(POOL).read_text()
    data = os.urandom(1000)
    path = cached_file(data, ".mcap")
    assert path.read_bytes() == data and cached_file(data, ".mcap") == path


# ---------------------------------------------------------------------------------------------
# slow: a real cluster, a worker killed mid-trial, Ctrl-C


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args: list[str], log: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True, **kw)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.mark.slow
def test_a_worker_killed_mid_trial_on_a_real_cluster_loses_no_trial(tmp_path):
    from distributed import Client

    dask = str(Path(sys.executable).with_name("dask"))
    address = f"tcp://127.0.0.1:{_free_port()}"
    procs = [_start([dask, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":")[-1],
                     "--no-dashboard"], tmp_path / "scheduler.log")]
    workers = {}
    try:
        for name in ("w0", "w1"):
            home = tmp_path / name
            home.mkdir()
            env = dict(os.environ, TMPDIR=str(home))  # each worker its own cache
            workers[name] = _start([dask, "worker", address, "--nthreads", "1", "--nworkers",
                                    "1", "--name", name, "--no-dashboard", "--local-directory",
                                    str(home)], tmp_path / f"{name}.log", env=env, cwd=home)
            procs.append(workers[name])
        out = tmp_path / "out"
        client = Client(address, timeout=30)
        client.wait_for_workers(2, timeout=120)
        run = _start([*map(str, [sys.executable, "-m", "vmnav.cli", "experiment", "run", out,
                                 *GRID, "--trials", "2", "--scheduler", address])],
                     tmp_path / "run.log")
        procs.append(run)
        killed = None
        deadline = time.monotonic() + 600
        while killed is None and time.monotonic() < deadline and run.poll() is None:
            names = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
            busy = [k for a, keys in client.processing().items() if names.get(a) == "w0"
                    for k in keys if str(k).startswith("trial-")]
            if busy:
                time.sleep(2.0)  # well into the trial
                if any(str(k) in map(str, busy) for keys in client.processing().values()
                       for k in keys):
                    os.killpg(workers["w0"].pid, signal.SIGKILL)
                    killed = str(busy[0])
            time.sleep(0.2)
        assert killed, "no trial ever ran on w0"
        assert run.wait(timeout=900) == 0, (tmp_path / "run.log").read_text()
        summary = json.loads((tmp_path / "run.log").read_text().strip().splitlines()[-1])
        trials = read_trials(out)
        assert summary["run"] == 4 and summary["errors"] == 0
        assert len(trials) == 4 and trials.key.is_unique and trials.reached.all()
        assert killed.removeprefix("trial-").rsplit("-", 1)[0] in set(trials.key)
        # the survivor got the prior as bytes, cached under its own TMPDIR
        cache = list((tmp_path / "w1").glob("vmnav-experiment-*/*.mcap"))
        prior = (out / "priors" / "explore-pool-0.mcap").read_bytes()
        assert any(p.read_bytes() == prior for p in cache)
        client.close()
    finally:
        for p in procs:
            _stop(p)


@pytest.mark.slow
def test_ctrl_c_leaves_out_dir_consistent_and_the_next_run_finishes(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "vmnav.cli", "experiment", "run", str(out), *GRID,
           "--trials", "3", "--workers", "2", "--record"]
    # as a terminal starts it: with Ctrl-C's default action, whatever this process inherited
    # (a background job of a script ignores SIGINT, and a child inherits that)
    run = _start(cmd, tmp_path / "run.log",
                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 600
        while not list((out / "trials").glob("*.parquet")) and time.monotonic() < deadline:
            time.sleep(0.2)
        os.killpg(run.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        assert run.wait(timeout=120) == 130
    finally:
        _stop(run)
    assert not list(out.rglob(".*.tmp-*"))
    done = read_trials(out)
    assert 1 <= len(done) < 6
    assert set(read_series(out).key) >= set(done.key)
    proc = run_cli("experiment", "run", str(out), *GRID, "--trials", "3", "--workers", "2",
                   "--record", timeout=900, check=True)
    summary = last_json(proc)
    assert summary["skipped"] == len(done) and summary["run"] == 6 - len(done)
    trials = read_trials(out)
    assert trials.key.is_unique and len(trials) == 6
    # --record kept every trial's MCAP: a whole recording of that very mission
    from vmnav.shared.analysis import mission_report

    for _, row in trials.iterrows():
        report = mission_report(out / "recordings" / f"{row.key}.mcap")
        assert report.uncertainty_mean == row.uncertainty_mean


def test_compose_has_a_dask_profile_of_single_threaded_workers():
    import shutil

    repo = Path(__file__).resolve().parents[1]
    binary = shutil.which("docker-compose") or str(Path(sys.executable).parent / "docker-compose")
    proc = subprocess.run([binary, "-f", str(repo / "compose.yaml"), "--profile", "dask", "config",
                           "--format", "json"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    services = json.loads(proc.stdout)["services"]
    scheduler, worker = services["dask-scheduler"], services["dask-worker"]
    assert scheduler["command"][:2] == ["dask", "scheduler"]
    assert any(p["published"] == "8786" for p in scheduler["ports"])
    assert worker["command"][:3] == ["dask", "worker", "tcp://dask-scheduler:8786"]
    assert worker["command"][worker["command"].index("--nthreads") + 1] == "1"
    assert worker["environment"]["OMP_NUM_THREADS"] == "1"


def test_summary_reports_every_variant_against_the_baselines():
    rows = []
    for seed in range(3):
        for planner, u in (("vm", 1.0), ("vm-heading", 1.5), ("sd", 2.0)):
            rows.append({"env": "e", "goal": 1, "planner": planner, "seed": seed,
                         "prior_seed": 0, "reached": True, "uncertainty_mean": u + seed,
                         "uncertainty_final": u, "rmse_m": 1.0, "distance_m": 100.0})
    s = summary_table(pd.DataFrame(rows)).set_index("pair")
    assert list(s.index) == ["vm/sd", "vm-heading/sd"]  # vm first, then the others
    assert s.loc["vm-heading/sd", "uncertainty_mean_ratio"] == pytest.approx(2.5 / 3.0)
    assert s.loc["vm/sd", "uncertainty_mean_ratio"] == pytest.approx(2.0 / 3.0)


def test_explore_config_changes_the_explorations_only(experiment, tmp_path):
    """--explore-config: the priors explored with the truth-fixed SLAM (services/slam/oracle.py),
    the missions with the real one; the OUT_DIR remembers it and refuses another."""
    out, _ = experiment
    fixed = tmp_path / "truth-fixed.toml"
    fixed.write_text('[services]\nslam = "vmnav.services.slam.oracle:make"\n')
    there = tmp_path / "fixed"
    grid = [*GRID[:5], "sd", "--max-sim-time", "20", "--explore-sim-time", "45", "--trials", "1",
            "--workers", "1"]  # a short mission: what it gives is not the point here
    run_cli("experiment", "run", str(there), *grid, "--explore-config", str(fixed),
            timeout=600, check=True)
    summary = json.loads((there / "priors" / "explore-pool-0.json").read_text())
    real = json.loads((out / "priors" / "explore-pool-0.json").read_text())
    assert summary["graph_rmse_m"] < 0.1 < real["graph_rmse_m"]
    settings = json.loads((there / "experiment.json").read_text())["settings"]
    assert settings["explore_config"]["services"] == {"slam": "vmnav.services.slam.oracle:make"}
    assert settings["config"]["services"] == {}  # the missions' SLAM is the real one
    (row,) = read_trials(there).itertuples()
    assert row.state == "running" and "time limit" in row.reason  # a mission ran, to its limit
    _one_line_error(run_cli("experiment", "run", str(there), *grid),
                    "holds another experiment (its explore_config differ)")
