"""The 3-DOF vehicle model and the velocity controllers."""

from __future__ import annotations

import numpy as np
import pytest

from vmnav.services.control.pid import VelocityPid
from vmnav.services.sim import vehicle
from vmnav.shared.config import ControlConfig, VehicleConfig

PARAMS = vehicle.VehicleParams.from_config(VehicleConfig())


def _run(tau, seconds, state=None, dt=0.02):
    s = np.zeros(6) if state is None else state
    trace = []
    for _ in range(round(seconds / dt)):
        s = vehicle.step(PARAMS, s, np.asarray(tau, float), dt)
        trace.append(s)
    return np.array(trace)


@pytest.mark.parametrize("thrust", [200.0, 800.0, -500.0])
def test_steady_surge_speed_equals_the_analytic_value(thrust):
    trace = _run([thrust, 0, 0], 120.0)
    expected = PARAMS.steady_speed(0, thrust)  # d_u u + d_uu u |u| = X
    assert trace[-1, 3] == pytest.approx(expected, rel=1e-4)
    d = PARAMS.d_lin[0] * expected + PARAMS.d_quad[0] * expected * abs(expected)
    assert d == pytest.approx(thrust)


def test_thrust_is_saturated():
    trace = _run([1e6, 0, 0], 120.0)
    assert trace[-1, 3] == pytest.approx(PARAMS.steady_speed(0, PARAMS.tau_max[0]), rel=1e-4)


def test_yaw_step_response_rises_without_overshoot_to_the_analytic_rate():
    moment = 200.0
    trace = _run([0, 0, moment], 60.0)
    r = trace[:, 5]
    steady = PARAMS.steady_speed(2, moment)
    assert r[-1] == pytest.approx(steady, rel=1e-4)
    assert np.all(np.diff(r) >= -1e-12) and r.max() <= steady * (1 + 1e-9)
    # the initial slope is tau / m33 (no damping at rest)
    assert r[0] / 0.02 == pytest.approx(moment / PARAMS.m33, rel=0.02)


def test_turning_while_moving_couples_surge_and_sway():
    trace = _run([600, 0, 200], 40.0)
    assert abs(trace[-1, 4]) > 0.01  # the sway the Coriolis terms induce in a turn


def _pid():
    c = ControlConfig()
    return VelocityPid(np.array([c.surge_kp, c.sway_kp, c.yaw_kp]),
                       np.array([c.surge_ki, c.sway_ki, c.yaw_ki]),
                       PARAMS.d_lin, PARAMS.d_quad, PARAMS.tau_max, c.integral_limit)


def test_velocity_pid_tracks_a_surge_and_yaw_rate_step():
    pid, s = _pid(), np.zeros(6)
    ref = np.array([1.0, 0.0, 0.1])
    rates = []
    for _ in range(400):  # 40 s at 10 Hz, the control rate
        tau = pid.update(ref, s[3:], 0.1)
        for _ in range(5):
            s = vehicle.step(PARAMS, s, tau, 0.02)
        rates.append(s[3:].copy())
    rates = np.array(rates)
    np.testing.assert_allclose(rates[-1], ref, atol=0.01)
    assert rates[:, 2].max() < 0.1 * 1.15  # yaw-rate overshoot under 15 % (surge coupling)
    assert np.argmax(rates[:, 2] > 0.09) <= 5  # 90 % of the yaw-rate step within 0.5 s
