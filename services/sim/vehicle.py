"""3-DOF (surge, sway, yaw) vehicle model at fixed depth, after Fossen (Handbook of Marine Craft
Hydrodynamics and Motion Control, 2011, Sec. 6.5 and 7.1):

    M nu_dot + C(nu) nu + D(nu) nu = tau,        eta_dot = R(psi) nu

    nu = (u, v, r) body-frame velocity, eta = (x, y, psi) pose in `map`,
    M = diag(m11, m22, m33) = diag(m + X_udot, m + Y_vdot, I_z + N_rdot)  (rigid body + added mass)
    C(nu) nu = (-m22 v r,  m11 u r,  (m22 - m11) u v)                    (Coriolis, diagonal M)
    D(nu) nu = (d_u + d_uu |u|) u,  (d_v + d_vv |v|) v,  (d_r + d_rr |r|) r   (linear + quadratic)
    tau saturated per axis.

Integrated with classic fourth-order Runge-Kutta at a fixed step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from vmnav.shared.config import VehicleConfig
from vmnav.shared.geometry import wrap_angle


@dataclass(frozen=True)
class VehicleParams:
    m11: float
    m22: float
    m33: float
    d_lin: np.ndarray  # (3,)
    d_quad: np.ndarray  # (3,)
    tau_max: np.ndarray  # (3,)

    @cached_property
    def d_lin_t(self) -> tuple[float, float, float]:
        return tuple(float(d) for d in self.d_lin)  # type: ignore[return-value]

    @cached_property
    def d_quad_t(self) -> tuple[float, float, float]:
        return tuple(float(d) for d in self.d_quad)  # type: ignore[return-value]

    @classmethod
    def from_config(cls, c: VehicleConfig) -> VehicleParams:
        return cls(
            c.mass_kg + c.added_mass_surge_kg,
            c.mass_kg + c.added_mass_sway_kg,
            c.inertia_z_kgm2 + c.added_inertia_yaw_kgm2,
            np.array([c.damping_surge_ns_per_m, c.damping_sway_ns_per_m,
                      c.damping_yaw_nms_per_rad]),
            np.array([c.quad_damping_surge_ns2_per_m2, c.quad_damping_sway_ns2_per_m2,
                      c.quad_damping_yaw_nms2_per_rad2]),
            np.array([c.max_surge_n, c.max_sway_n, c.max_yaw_nm]),
        )

    def steady_speed(self, axis: int, tau: float) -> float:
        """Steady-state velocity on one axis under constant force, no coupling:
        d_lin s + d_quad s |s| = tau."""
        a, b = self.d_quad[axis], self.d_lin[axis]
        mag = abs(tau)
        s = mag / b if a == 0 else (-b + np.sqrt(b * b + 4 * a * mag)) / (2 * a)
        return float(np.sign(tau) * s)


def saturate(params: VehicleParams, tau: np.ndarray) -> np.ndarray:
    return np.clip(tau, -params.tau_max, params.tau_max)


def _derivative(p: VehicleParams, s: tuple[float, ...], tau: tuple[float, float, float]
                ) -> tuple[float, ...]:
    """d/dt (x, y, psi, u, v, r). Plain floats: for six states numpy's overhead dominates."""
    _, _, psi, u, v, r = s
    (d_u, d_v, d_r), (q_u, q_v, q_r) = p.d_lin_t, p.d_quad_t
    u_dot = (tau[0] + p.m22 * v * r - (d_u + q_u * abs(u)) * u) / p.m11
    v_dot = (tau[1] - p.m11 * u * r - (d_v + q_v * abs(v)) * v) / p.m22
    r_dot = (tau[2] - (p.m22 - p.m11) * u * v - (d_r + q_r * abs(r)) * r) / p.m33
    c, sn = math.cos(psi), math.sin(psi)
    return (c * u - sn * v, sn * u + c * v, r, u_dot, v_dot, r_dot)


def step(params: VehicleParams, state: np.ndarray, tau: np.ndarray, dt: float) -> np.ndarray:
    """One RK4 step of (x, y, psi, u, v, r) under saturated tau held constant over dt."""
    t = tuple(float(f) for f in saturate(params, tau))
    s0 = tuple(float(f) for f in state)
    k1 = _derivative(params, s0, t)
    k2 = _derivative(params, tuple(a + 0.5 * dt * b for a, b in zip(s0, k1, strict=True)), t)
    k3 = _derivative(params, tuple(a + 0.5 * dt * b for a, b in zip(s0, k2, strict=True)), t)
    k4 = _derivative(params, tuple(a + dt * b for a, b in zip(s0, k3, strict=True)), t)
    out = np.array([a + dt / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
                    for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4, strict=True)])
    out[2] = wrap_angle(out[2])
    return out
