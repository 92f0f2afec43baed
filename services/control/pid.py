"""Velocity control: per axis, model feed-forward plus PI on the velocity error.

    tau = d_lin * v_ref + d_quad * v_ref |v_ref|  +  k_p e + k_i integral(e),   e = v_ref - v

The feed-forward cancels the damping the vehicle model has at the set-point; the PI takes the
rest. The integral stops growing while the output is saturated (anti-windup) and is bounded.
"""

from __future__ import annotations

import numpy as np


class VelocityPid:
    def __init__(self, kp: np.ndarray, ki: np.ndarray, d_lin: np.ndarray, d_quad: np.ndarray,
                 tau_max: np.ndarray, integral_limit: float) -> None:
        self.kp, self.ki, self.d_lin, self.d_quad = kp, ki, d_lin, d_quad
        self.tau_max, self.limit = tau_max, integral_limit
        self.integral = np.zeros(3)

    def update(self, reference: np.ndarray, measured: np.ndarray, dt_s: float) -> np.ndarray:
        error = reference - measured
        feed_forward = self.d_lin * reference + self.d_quad * reference * np.abs(reference)
        trial = np.clip(self.integral + error * dt_s, -self.limit, self.limit)
        tau = feed_forward + self.kp * error + self.ki * trial
        saturated = np.abs(tau) > self.tau_max
        self.integral = np.where(saturated, self.integral, trial)
        return np.clip(feed_forward + self.kp * error + self.ki * self.integral,
                       -self.tau_max, self.tau_max)
