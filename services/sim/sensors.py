"""DVL and IMU error models: white noise (the paper's sigmas) plus slowly varying errors, each a
first-order Gauss-Markov process  x_{k+1} = a x_k + sqrt(1 - a^2) sigma w_k,  a = exp(-dt / tau),
started from its stationary distribution N(0, sigma^2)."""

from __future__ import annotations

import math

import numpy as np

from vmnav.shared.config import DvlConfig, ImuConfig
from vmnav.shared.geometry import wrap_angle


class GaussMarkov:
    def __init__(self, sigma: float, tau_s: float, rng: np.random.Generator, size: int = 1):
        self.sigma, self.tau_s, self.rng = sigma, tau_s, rng
        self.value = rng.normal(0.0, sigma, size) if sigma > 0 else np.zeros(size)

    def advance(self, dt_s: float) -> np.ndarray:
        if self.sigma > 0:
            a = math.exp(-dt_s / self.tau_s)
            self.value = a * self.value + math.sqrt(1 - a * a) * self.sigma * self.rng.normal(
                0.0, 1.0, self.value.shape)
        return self.value


class DvlModel:
    """Body-frame velocity: (1 + scale) * v_true + bias + white noise, per axis."""

    def __init__(self, cfg: DvlConfig, noise_rng: np.random.Generator,
                 drift_rng: np.random.Generator) -> None:
        self.sigma = cfg.sigma_mps
        self.rng = noise_rng
        self.scale = GaussMarkov(cfg.scale_sigma, cfg.scale_tau_s, drift_rng, 2)
        self.bias = GaussMarkov(cfg.bias_sigma_mps, cfg.bias_tau_s, drift_rng, 2)
        self.dt_s = 1.0 / cfg.rate_hz

    def sample(self, uv_true: np.ndarray) -> np.ndarray:
        scale = self.scale.advance(self.dt_s)
        bias = self.bias.advance(self.dt_s)
        return (1.0 + scale) * uv_true + bias + self.rng.normal(0.0, self.sigma, 2)


class ImuModel:
    """Heading = yaw_true + slowly wandering bias + white noise; yaw rate with white noise."""

    def __init__(self, cfg: ImuConfig, noise_rng: np.random.Generator,
                 drift_rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = noise_rng
        self.bias = GaussMarkov(cfg.heading_bias_sigma_rad, cfg.heading_bias_tau_s, drift_rng)
        self.dt_s = 1.0 / cfg.rate_hz

    def sample(self, yaw_true: float, yaw_rate_true: float) -> tuple[float, float]:
        bias = float(self.bias.advance(self.dt_s)[0])
        noise = self.rng.normal(0.0, 1.0, 2)
        yaw = wrap_angle(yaw_true + bias + self.cfg.sigma_yaw_rad * noise[0])
        return yaw, yaw_rate_true + self.cfg.sigma_yaw_rate_radps * float(noise[1])
