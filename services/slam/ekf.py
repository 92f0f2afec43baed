"""Dead reckoning: an extended Kalman filter (filterpy) on (x, y, yaw), or (x, y, yaw, b) with
the AHRS heading's bias b as a state.

Predict with each DVL sample, body velocity rotated by the current heading and the latest IMU yaw
rate; update with each IMU heading.

    x_k+1 = x_k + R(yaw) [u, v] dt,  yaw_k+1 = yaw_k + r dt
    F = [[1, 0, -(sin(yaw) u + cos(yaw) v) dt], [0, 1, (cos(yaw) u - sin(yaw) v) dt], [0, 0, 1]]

Without the bias state the AHRS heading is taken as unbiased, so the filter's heading follows
its slowly wandering bias. With it (`bias_sigma_rad` > 0), the bias is a first-order
Gauss-Markov process of that stationary sigma and correlation time, as the sensor's spec gives
it, and the AHRS measures yaw + b:

    b_k+1 = exp(-dt / tau) b_k  (+ noise of variance sigma_b^2 (1 - exp(-2 dt / tau))),
    z = yaw + b,  H = [0, 0, 1, 1]

The yaw rate is the IMU's latest sample, held until the next one (`yaw_rate_hold_s`, the IMU's
sample interval), so one sample's noise turns the heading for that whole interval: the
heading's process noise per DVL step of dt is sigma_r^2 dt T_hold, the random walk the held
samples make. sigma_r^2 dt^2, as if each DVL step had a rate sample of its own, understates it
by T_hold / dt (7x on vmnav's sensors) and leaves the filter's heading NEES at 5-7 over a whole
exploration; it is still SLAM's default (`slam.dead_reckoning_rate_hold` off), because with
the true walk the loops get worse: with the rival window the default 15 m, one of the nine
priors accepts loops a trestle bent (18.5 m) off; with a 30 m window in view that clique is
gone, but loops 1.0-1.9 m off stay on four (matches of structure 18-24 m away, their heading
0.7-2.6 deg off), where the default lets one in (README, "The priors").

The yaw-rate gyro carries the heading between AHRS samples, and a start heading known better
than the bias lets the filter tell the two apart for as long as the gyro's random walk stays
below the bias's sigma (about 15 min on vmnav's IMU). What the filter cannot tell apart is the
drift SLAM removes.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from vmnav.shared.config import VmnavConfig
from vmnav.shared.geometry import rotation, wrap_angle


class DeadReckoning:
    def __init__(self, start: tuple[float, float, float], start_sigmas: tuple[float, ...],
                 dvl_sigma_mps: float, yaw_sigma_rad: float, yaw_rate_sigma_radps: float,
                 bias_sigma_rad: float = 0.0, bias_tau_s: float = math.inf,
                 yaw_rate_hold_s: float | None = None) -> None:
        """`yaw_rate_hold_s`: how long each yaw-rate sample is used (the IMU's sample
        interval; None: one DVL step, as if every step had a sample of its own)."""
        self.with_bias = bias_sigma_rad > 0
        self.yaw_rate_hold_s = yaw_rate_hold_s
        self.bias_sigma, self.bias_tau = bias_sigma_rad, bias_tau_s
        n = 4 if self.with_bias else 3
        self.ekf = ExtendedKalmanFilter(dim_x=n, dim_z=1)
        self.ekf.x = np.concatenate([np.asarray(start, dtype=float), np.zeros(n - 3)])
        self.ekf.P = np.diag(np.square([*start_sigmas, bias_sigma_rad][:n]))
        self._h = np.array([[0.0, 0.0, 1.0, 1.0][:n]])
        self.ekf.R = np.array([[yaw_sigma_rad**2]])
        self.q_uv = dvl_sigma_mps**2
        self.q_r = yaw_rate_sigma_radps**2
        self.yaw_rate = 0.0
        self.last_ns: int | None = None
        self.distance_m = 0.0

    @classmethod
    def from_config(cls, start: tuple[float, float, float], config: VmnavConfig
                    ) -> DeadReckoning:
        """SLAM's filter: the start pose with `slam.prior_sigmas`, the sensors' noise from
        `sim.dvl` and `sim.imu`, the AHRS bias as a state when `slam.dead_reckoning_bias`, and
        the yaw rate's noise over its hold when `slam.dead_reckoning_rate_hold`."""
        slam, dvl, imu = config.slam, config.sim.dvl, config.sim.imu
        bias = ((imu.heading_bias_sigma_rad, imu.heading_bias_tau_s) if slam.dead_reckoning_bias
                else (0.0, math.inf))
        hold = 1.0 / imu.rate_hz if slam.dead_reckoning_rate_hold else None
        return cls(start, slam.prior_sigmas, dvl.sigma_mps, imu.sigma_yaw_rad,
                   imu.sigma_yaw_rate_radps, *bias, yaw_rate_hold_s=hold)

    @property
    def pose(self) -> np.ndarray:
        """(x, y, yaw): the vehicle's, without the bias."""
        return self.ekf.x[:3].copy()

    @property
    def bias_rad(self) -> float:
        """The AHRS heading bias the filter estimates (0 without the bias state)."""
        return float(self.ekf.x[3]) if self.with_bias else 0.0

    def on_dvl(self, stamp_ns: int, u: float, v: float) -> None:
        if self.last_ns is None:
            self.last_ns = stamp_ns
            return
        dt = (stamp_ns - self.last_ns) / 1e9
        self.last_ns = stamp_ns
        if self.with_bias:
            self._predict_with_bias(dt, u, v)
        else:
            x, y, yaw = self.ekf.x
            c, s = math.cos(yaw), math.sin(yaw)
            F = np.array([[1, 0, -(s * u + c * v) * dt], [0, 1, (c * u - s * v) * dt],
                          [0, 0, 1]])
            G = rotation(yaw) * dt
            Q = np.zeros((3, 3))
            Q[:2, :2] = G @ (np.eye(2) * self.q_uv) @ G.T
            Q[2, 2] = self._yaw_noise(dt)
            self.ekf.x = np.array([x + (c * u - s * v) * dt, y + (s * u + c * v) * dt,
                                   wrap_angle(yaw + self.yaw_rate * dt)])
            self.ekf.P = F @ self.ekf.P @ F.T + Q
        self.distance_m += math.hypot(u, v) * dt

    def _yaw_noise(self, dt: float) -> float:
        """The heading's process noise over a DVL step of `dt` (module docstring)."""
        hold = dt if self.yaw_rate_hold_s is None else self.yaw_rate_hold_s
        return self.q_r * dt * hold

    def _predict_with_bias(self, dt: float, u: float, v: float) -> None:
        x, y, yaw, b = self.ekf.x
        c, s = math.cos(yaw), math.sin(yaw)
        phi = math.exp(-dt / self.bias_tau)
        F = np.array([[1, 0, -(s * u + c * v) * dt, 0], [0, 1, (c * u - s * v) * dt, 0],
                      [0, 0, 1, 0], [0, 0, 0, phi]])
        G = rotation(yaw) * dt
        Q = np.zeros((4, 4))
        Q[:2, :2] = G @ (np.eye(2) * self.q_uv) @ G.T
        Q[2, 2] = self._yaw_noise(dt)
        Q[3, 3] = self.bias_sigma**2 * (1.0 - phi * phi)
        self.ekf.x = np.array([x + (c * u - s * v) * dt, y + (s * u + c * v) * dt,
                               wrap_angle(yaw + self.yaw_rate * dt), phi * b])
        self.ekf.P = F @ self.ekf.P @ F.T + Q

    def on_imu(self, yaw_meas: float, yaw_rate: float) -> None:
        self.yaw_rate = yaw_rate
        h = self._h
        heading = ((lambda x: np.array([x[2] + x[3]])) if self.with_bias
                   else (lambda x: np.array([x[2]])))
        self.ekf.update(np.array([yaw_meas]), lambda _x: h, heading,
                        residual=lambda a, b: np.array([wrap_angle(a[0] - b[0])]))
        self.ekf.x[2] = wrap_angle(self.ekf.x[2])
