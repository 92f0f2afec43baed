"""The benchmarks run and report their figures (the figures themselves are never asserted:
this machine is shared and noisy)."""

from __future__ import annotations

import json

from .conftest import run_cli


def test_bench_sim_reports_its_figures():
    proc = run_cli("bench", "sim", "--repeats", "1", "--sim-seconds", "2", "--json", check=True)
    figures = json.loads(proc.stdout)  # stdout is the JSON alone
    assert figures["real_time_factor"] > 0 and figures["sonar_images_per_s"] > 0


def test_bench_bus_reports_its_figures():
    proc = run_cli("bench", "bus", "--ticks", "30", "--repeats", "1", "--messages", "50",
                   "--json", timeout=300, check=True)
    figures = json.loads(proc.stdout)  # stdout is the JSON alone
    for key in ("ticks_per_s_inproc", "ticks_per_s_zenoh", "throughput_1kb_msgs_per_s",
                "throughput_100kb_mb_per_s", "latency_1kb_ms"):
        assert figures[key] > 0


def test_bench_slam_explores_when_needed_and_times_keyframes(tmp_path):
    import subprocess
    from pathlib import Path

    from .conftest import VMNAV

    pool = Path(__file__).parent / "fixtures" / "pool.toml"
    proc = subprocess.run([*VMNAV, "bench", "slam", "--world", str(pool), "--laps", "1",
                           "--json"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)  # stdout is the JSON alone
    assert figures["keyframes"] > 20
    assert (tmp_path / "recordings" / "explore-pool-0.mcap").exists()
    assert "ahrs" not in figures["factors"]
    assert figures["factors"]["odometry"] == figures["keyframes"] - 1
    # --config replaces the recorded config: the AHRS factors, one per keyframe
    ahrs = tmp_path / "ahrs.toml"
    ahrs.write_text("[slam]\nahrs_bias_factors = true\n")
    proc = subprocess.run([*VMNAV, "bench", "slam", "--world", str(pool), "--laps", "1",
                           "--config", str(ahrs), "--json"], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    with_ahrs = json.loads(proc.stdout)
    assert with_ahrs["keyframes"] == figures["keyframes"]  # dead reckoning makes them
    assert with_ahrs["factors"]["ahrs"] == with_ahrs["keyframes"]
    ahrs.write_text("[slam]\nahrs_bias = true\n")
    proc = subprocess.run([*VMNAV, "bench", "slam", "--world", str(pool), "--config", str(ahrs)],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 1 and "slam.ahrs_bias" in proc.stderr


def test_bench_planner_times_utility_and_astar_per_replan(tmp_path):
    from pathlib import Path

    pool = Path(__file__).parent / "fixtures" / "pool.toml"
    proc = run_cli("bench", "planner", "--world", str(pool), "--positions", "3", "--json",
                   timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)["pool"]  # stdout is the JSON alone
    # the paper's Table I, and the variants
    assert set(figures) == {"em", "vm", "vm-rel", "vm-heading", "vm-heading-rel",
                            "vm-rel-search", "vm-heading-rel-search", "sd"}
    assert all(row["replans"] == 9 for row in figures.values())  # 3 positions x 3 goals
    assert figures["sd"]["candidates_median"] == 1 < figures["vm"]["candidates_median"]
    assert figures["em"]["candidates_median"] == figures["vm"]["candidates_median"]
    # the search strategies: vm-rel's candidates and the search's path, its time apart
    for name in ("vm-rel-search", "vm-heading-rel-search"):
        assert figures[name]["candidates_median"] == figures["vm-rel"]["candidates_median"] + 1
        assert figures[name]["search_ms_median"] > 0
    assert "search_ms_median" not in figures["vm-rel"]
    for row in figures.values():
        assert row["utility_ms_median"] > 0 and row["astar_ms_median"] >= 0
        assert row["utility_cpu_ms_median"] > 0
    # belief propagation costs far more than a look-up in the virtual map
    assert figures["em"]["utility_cpu_ms_median"] > 10 * figures["vm"]["utility_cpu_ms_median"]
