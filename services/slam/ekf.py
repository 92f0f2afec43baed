"""Dead reckoning: an extended Kalman filter (filterpy) on (x, y, yaw).

Predict with each DVL sample, body velocity rotated by the current heading and the latest IMU yaw
rate; update with each IMU heading. The heading's slow bias is unobservable here: that is the
drift SLAM removes.

    x_k+1 = x_k + R(yaw) [u, v] dt,  yaw_k+1 = yaw_k + r dt
    F = [[1, 0, -(sin(yaw) u + cos(yaw) v) dt], [0, 1, (cos(yaw) u - sin(yaw) v) dt], [0, 0, 1]]
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from vmnav.shared.geometry import rotation, wrap_angle


class DeadReckoning:
    def __init__(self, start: tuple[float, float, float], start_sigmas: tuple[float, ...],
                 dvl_sigma_mps: float, yaw_sigma_rad: float, yaw_rate_sigma_radps: float) -> None:
        self.ekf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
        self.ekf.x = np.array(start, dtype=float)
        self.ekf.P = np.diag(np.square(start_sigmas))
        self.ekf.R = np.array([[yaw_sigma_rad**2]])
        self.q_uv = dvl_sigma_mps**2
        self.q_r = yaw_rate_sigma_radps**2
        self.yaw_rate = 0.0
        self.last_ns: int | None = None
        self.distance_m = 0.0

    @property
    def pose(self) -> np.ndarray:
        return self.ekf.x.copy()

    def on_dvl(self, stamp_ns: int, u: float, v: float) -> None:
        if self.last_ns is None:
            self.last_ns = stamp_ns
            return
        dt = (stamp_ns - self.last_ns) / 1e9
        self.last_ns = stamp_ns
        x, y, yaw = self.ekf.x
        c, s = math.cos(yaw), math.sin(yaw)
        F = np.array([[1, 0, -(s * u + c * v) * dt], [0, 1, (c * u - s * v) * dt], [0, 0, 1]])
        G = rotation(yaw) * dt
        Q = np.zeros((3, 3))
        Q[:2, :2] = G @ (np.eye(2) * self.q_uv) @ G.T
        Q[2, 2] = self.q_r * dt * dt
        self.ekf.x = np.array([x + (c * u - s * v) * dt, y + (s * u + c * v) * dt,
                               wrap_angle(yaw + self.yaw_rate * dt)])
        self.ekf.P = F @ self.ekf.P @ F.T + Q
        self.distance_m += math.hypot(u, v) * dt

    def on_imu(self, yaw_meas: float, yaw_rate: float) -> None:
        self.yaw_rate = yaw_rate
        self.ekf.update(np.array([yaw_meas]), lambda _x: np.array([[0.0, 0.0, 1.0]]),
                        lambda x: np.array([x[2]]),
                        residual=lambda a, b: np.array([wrap_angle(a[0] - b[0])]))
        self.ekf.x[2] = wrap_angle(self.ekf.x[2])
