"""Dead reckoning's EKF (services/slam/ekf.py) on the simulator's own sensor models: with the
AHRS bias as a state it follows the true heading, not the bias, and says how well it does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vmnav.services.sim.sensors import DvlModel, ImuModel
from vmnav.services.slam.ekf import DeadReckoning
from vmnav.shared.config import VmnavConfig
from vmnav.shared.geometry import wrap_angle


def drive(seed: int, with_bias: bool, duration_s: float = 600.0, held: bool = True):
    """A 1 m/s drive with gentle turns, sensed by the sim's DVL and IMU models (seeded); the
    filter's heading error, its heading variance and bias, and the true bias, per IMU sample."""
    sim = VmnavConfig().sim
    imu_cfg, dvl_cfg = sim.imu, sim.dvl
    rng = np.random.default_rng(seed)
    imu = ImuModel(imu_cfg, np.random.default_rng([seed, 1]), np.random.default_rng([seed, 2]))
    dvl = DvlModel(dvl_cfg, np.random.default_rng([seed, 3]), np.random.default_rng([seed, 4]))
    bias = (imu_cfg.heading_bias_sigma_rad, imu_cfg.heading_bias_tau_s) if with_bias \
        else (0.0, math.inf)
    phase = rng.uniform(0, 2 * math.pi)
    start_yaw = 0.3 + 1.5 * math.sin(phase)  # known to 0.01 rad, as a run's start is
    dt_dvl, dt_imu = 1.0 / dvl_cfg.rate_hz, 1.0 / imu_cfg.rate_hz
    # held: the yaw-rate sample's noise lasts until the next sample (slam.dead_reckoning_
    # rate_hold); else as if each DVL step had a sample of its own (SLAM's default)
    f = DeadReckoning((0.0, 0.0, start_yaw + 0.01 * rng.normal()), (0.1, 0.1, 0.01),
                      dvl_cfg.sigma_mps, imu_cfg.sigma_yaw_rad, imu_cfg.sigma_yaw_rate_radps,
                      *bias, yaw_rate_hold_s=dt_imu if held else None)
    next_imu, rows = 0.0, []
    for k in range(int(duration_s / dt_dvl)):
        t = k * dt_dvl
        yaw = 0.3 + 1.5 * math.sin(t / 90.0 + phase)
        rate = 1.5 / 90.0 * math.cos(t / 90.0 + phase)
        if t >= next_imu:
            next_imu += dt_imu
            z, r = imu.sample(yaw, rate)
            f.on_imu(z, r)
            rows.append((wrap_angle(f.pose[2] - yaw), f.ekf.P[2, 2], f.bias_rad,
                         float(imu.bias.value[0]), f.ekf.P[3, 3] if with_bias else 0.0))
        u, v = dvl.sample(np.array([1.0, 0.0]))
        f.on_dvl(int(t * 1e9), float(u), float(v))
    return np.array(rows)


def test_bias_state_follows_the_heading_not_the_bias() -> None:
    plain = np.concatenate([drive(s, False) for s in range(4)])
    runs = [drive(s, True) for s in range(4)]
    biased = np.concatenate([r[:, 0] for r in runs])

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(a**2)))

    # without the state the heading error is the bias; with it the gyro carries the heading,
    # and only the gyro's random walk is left
    assert rms(plain[:, 0]) == pytest.approx(rms(plain[:, 3]), rel=0.25)
    assert rms(biased) < 0.75 * rms(plain[:, 0])  # 0.61 on these seeds
    # ... and the filter knows how well it does: the heading's NEES and the bias's are near 1
    rows = np.concatenate(runs)
    nees_heading = float(np.mean(rows[:, 0] ** 2 / rows[:, 1]))
    nees_bias = float(np.mean((rows[:, 2] - rows[:, 3]) ** 2 / rows[:, 4]))
    assert 0.3 < nees_heading < 3.0
    assert 0.3 < nees_bias < 3.0


def test_over_an_exploration_the_filter_still_knows_its_heading_error() -> None:
    # half an hour, as an exploration lasts: the gyro's random walk has grown past the bias's
    # sigma, and only a process noise that counts each held rate sample's whole interval keeps
    # the heading's NEES near 1 (per DVL step alone it understates the walk 7x: NEES above 3)
    held = np.concatenate([drive(s, True, 1800.0) for s in (10, 11)])
    per_step = np.concatenate([drive(s, True, 1800.0, held=False) for s in (10, 11)])

    def nees(rows: np.ndarray) -> float:
        return float(np.mean(rows[:, 0] ** 2 / rows[:, 1]))

    assert 0.3 < nees(held) < 3.0
    assert nees(per_step) > 3.0
    assert np.sqrt(np.mean(held[:, 0] ** 2)) < 1.1 * np.sqrt(np.mean(per_step[:, 0] ** 2))


def test_without_the_state_the_heading_follows_the_bias() -> None:
    rows = drive(0, False)
    # heading error and true bias move together: the filter takes the AHRS at its word
    assert np.corrcoef(rows[:, 0], rows[:, 3])[0, 1] > 0.9
    assert np.all(rows[:, 2] == 0.0)


@pytest.mark.parametrize("with_bias", [False, True])
def test_pose_is_x_y_yaw(with_bias: bool) -> None:
    f = DeadReckoning((1.0, 2.0, 0.5), (0.1, 0.1, 0.01), 0.01, 0.015, 0.002,
                      *((0.026, 900.0) if with_bias else (0.0, math.inf)))
    assert f.pose.shape == (3,)
    assert f.ekf.x.shape == ((4,) if with_bias else (3,))
    f.on_dvl(0, 1.0, 0.0)
    f.on_dvl(10**9, 1.0, 0.0)  # 1 s at 1 m/s along a heading of 0.5 rad
    assert f.pose[:2] == pytest.approx([1.0 + math.cos(0.5), 2.0 + math.sin(0.5)])


def test_slams_filter_counts_the_held_rate_noise_only_when_asked() -> None:
    # off by default (README, "The priors": with it one prior accepted a loop 18.5 m off)
    cfg = VmnavConfig()
    assert DeadReckoning.from_config((0.0, 0.0, 0.0), cfg).yaw_rate_hold_s is None
    on = cfg.with_overrides(slam={"dead_reckoning_rate_hold": True})
    f = DeadReckoning.from_config((0.0, 0.0, 0.0), on)
    assert f.yaw_rate_hold_s == pytest.approx(1.0 / cfg.sim.imu.rate_hz)
    assert f._yaw_noise(0.02) == pytest.approx(f.q_r * 0.02 / cfg.sim.imu.rate_hz)
