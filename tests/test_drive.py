"""The simulator and guidance/control in closed loop: sensor statistics and rates measured from
recordings against truth, route following, collisions, dead-reckoning drift, determinism."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vmnav.services.control.service import route_of
from vmnav.shared.analysis import (
    cross_track_errors,
    dead_reckoning_error,
    error_at_distance,
    load_run,
)
from vmnav.shared.config import load_config
from vmnav.shared.geometry import wrap_angle
from vmnav.shared.recording import inspect, iter_envelopes, payload_digest
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph
from vmnav.shared.world import load_world

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")
NO_DRIFT = {"dvl": {"scale_sigma": 0.0, "bias_sigma_mps": 0.0},
            "imu": {"heading_bias_sigma_rad": 0.0}}


def drive(path: Path, world: str = POOL, route: str = "explore", sim_s: float = 120.0,
          seed: int = 0, runner: str = "inproc", sim: dict | None = None):
    cfg = load_config(run={"seed": seed, "max_sim_time_s": sim_s},
                      mission={"world": world, "route": route},
                      control={"pose_source": "sim/truth"}, sim=sim or {})
    return launch("drive", graph("drive"), cfg, runner, path), cfg


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("drive") / "pool.mcap"
    result, cfg = drive(path, sim_s=300.0, sim=NO_DRIFT)
    return path, result, cfg


def _truth_at(envs, stamps):
    truth = [(e.stamp_ns, vars(e.decode())) for e in envs if e.topic == "sim/truth"]
    t = np.array([s for s, _ in truth])
    idx = np.clip(np.searchsorted(t, stamps), 0, len(t) - 1)
    assert np.all(t[idx] - stamps <= 20_000_000)  # the truth sample at or just after
    return [truth[i][1] for i in idx]


def test_sensor_rates_are_exact(pool_run):
    path, result, _ = pool_run
    counts = {c.topic: c.count for c in inspect(path).channels}
    end_s = result.end_ns / 1e9
    assert counts["sim/truth"] == counts["sensors/dvl"] == round(end_s * 50) + 1
    assert counts["sensors/imu"] == int(end_s * 7) + 1
    assert counts["sensors/sonar"] == round(end_s * 5) + 1
    imu = [e.stamp_ns for e in iter_envelopes(path) if e.topic == "sensors/imu"]
    assert imu[:4] == [0, 142857143, 285714286, 428571429]


def test_dvl_and_imu_noise_match_the_config(pool_run):
    path, _, cfg = pool_run
    envs = list(iter_envelopes(path))
    dvl = [e for e in envs if e.topic == "sensors/dvl"]
    truth = _truth_at(envs, np.array([e.stamp_ns for e in dvl]))
    pairs = [(vars(e.decode()), t) for e, t in zip(dvl, truth, strict=True)]
    du = np.array([m["u_mps"] - t["u_mps"] for m, t in pairs])
    dv = np.array([m["v_mps"] - t["v_mps"] for m, t in pairs])
    for residual in (du, dv):
        assert np.std(residual) == pytest.approx(cfg.sim.dvl.sigma_mps, rel=0.10)
        assert abs(np.mean(residual)) < 0.01
    imu = [e for e in envs if e.topic == "sensors/imu"]
    truth = _truth_at(envs, np.array([e.stamp_ns for e in imu]))
    dyaw = np.array([wrap_angle(vars(e.decode())["yaw_rad"] - t["yaw_rad"])
                     for e, t in zip(imu, truth, strict=True)])
    assert np.std(dyaw) == pytest.approx(cfg.sim.imu.sigma_yaw_rad, rel=0.10)


def test_the_route_is_followed_within_a_cross_track_bound(pool_run):
    path, result, cfg = pool_run
    assert result.status.state == "reached"
    run = load_run(path)
    xte = cross_track_errors(run.truth.xy, route_of(load_world(POOL), cfg.mission))
    assert np.mean(xte) < 0.5
    assert np.max(xte) < 3.0  # the worst is cutting the 90-degree corners


def test_driving_into_a_structure_ends_the_run_with_a_collision(tmp_path):
    # goal 2 of the pool lies behind the row of piles: the straight route runs into a pile
    result, _ = drive(tmp_path / "crash.mcap", route="goal2", sim_s=200.0)
    assert result.status.state == "failed"
    assert "collided" in result.status.reason
    assert load_run(tmp_path / "crash.mcap").collided


def test_slow_sensor_errors_make_dead_reckoning_drift_metres_per_100m(tmp_path):
    world = tmp_path / "open.toml"
    world.write_text(
        'name = "open"\nbounds_m = [0, 0, 300, 60]\nstart = { x_m = 10, y_m = 30 }\n'
        "goals = [[250, 30], [200, 30], [150, 30]]\nexplore = [[10, 30], [250, 30]]\n"
        '[[structures]]\nkind = "circle"\ncenter = [290, 5]\nradius_m = 1.0\n')
    drifts, white = [], []
    for seed in (0, 1, 2):
        drive(tmp_path / "d.mcap", world=str(world), sim_s=160.0, seed=seed)
        drifts.append(error_at_distance(*dead_reckoning_error(load_run(tmp_path / "d.mcap")), 100))
        drive(tmp_path / "w.mcap", world=str(world), sim_s=160.0, seed=seed, sim=NO_DRIFT)
        white.append(error_at_distance(*dead_reckoning_error(load_run(tmp_path / "w.mcap")), 100))
    assert 1.0 <= np.median(drifts) <= 8.0  # a few metres per 100 m, as real AUVs drift
    assert np.median(white) < 1.0  # the paper's white noise alone drifts far less


def test_the_same_drive_is_identical_under_both_runners(tmp_path):
    digests = []
    for runner in ("inproc", "zenoh"):
        drive(tmp_path / f"{runner}.mcap", sim_s=15.0, runner=runner)
        digests.append(payload_digest(tmp_path / f"{runner}.mcap"))
    assert digests[0] == digests[1]
    drive(tmp_path / "other.mcap", sim_s=15.0, seed=1)
    assert payload_digest(tmp_path / "other.mcap") != digests[0]
