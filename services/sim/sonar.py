"""Forward-looking imaging sonar: a polar intensity image (range bins x beams, uint8) made by ray
casting the world.

For each beam, `rays_per_beam` rays spread across the beam's width find the first wall (nothing
beyond range_max, nothing behind the first hit: occlusion). Each hit returns
gain * cos(incidence) * (1 - attenuation * range), placed at the measured range
r + N(0, sigma_r) and bearing b + N(0, sigma_theta). The image is then spread along range and
across beams (Gaussian), multiplied by unit-mean exponential speckle, and given Rayleigh
background noise and a few clutter blobs. What SLAM gets is this image: features must be found
with CFAR, never read from the geometry.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter

from vmnav.services.sim.geometry import WorldGeometry
from vmnav.shared.config import SonarConfig
from vmnav.shared.messages import SonarImage


class SonarModel:
    def __init__(self, cfg: SonarConfig, geometry: WorldGeometry, rng: np.random.Generator):
        self.cfg, self.geometry, self.rng = cfg, geometry, rng
        self.bearings = np.radians(np.linspace(cfg.aperture_min_deg, cfg.aperture_max_deg,
                                               cfg.n_beams))
        self.beam_step = float(self.bearings[1] - self.bearings[0])
        k = cfg.rays_per_beam
        offsets = (np.arange(k) - (k - 1) / 2) / k * self.beam_step
        self.ray_bearings = (self.bearings[:, None] + offsets[None, :]).ravel()
        self.bin_m = (cfg.range_max_m - cfg.range_min_m) / cfg.n_bins
        impulse = np.zeros((9, 9))
        impulse[4, 4] = 1.0
        peak = gaussian_filter(impulse, (cfg.spread_bins, cfg.spread_beams)).max()
        self.spread_gain = 1.0 / peak  # a point return keeps its peak intensity after spreading
        self.bearings_tuple = tuple(float(b) for b in self.bearings)

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        cfg, rng = self.cfg, self.rng
        t, cos_inc = self.geometry.cast(np.array([x, y]), yaw + self.ray_bearings)
        seen = (t >= cfg.range_min_m) & (t <= cfg.range_max_m)
        r = t[seen] + rng.normal(0.0, cfg.sigma_range_m, int(seen.sum()))
        b = self.ray_bearings[seen] + rng.normal(0.0, cfg.sigma_bearing_rad, int(seen.sum()))
        amp = cfg.return_gain * cos_inc[seen] * np.clip(1.0 - cfg.attenuation_per_m * r, 0, 1)
        rows = np.floor((r - cfg.range_min_m) / self.bin_m).astype(int)
        cols = np.rint((b - self.bearings[0]) / self.beam_step).astype(int)
        ok = (rows >= 0) & (rows < cfg.n_bins) & (cols >= 0) & (cols < cfg.n_beams)
        image = np.zeros((cfg.n_bins, cfg.n_beams))
        np.maximum.at(image, (rows[ok], cols[ok]), amp[ok])
        n_clutter = rng.poisson(cfg.clutter_per_image)
        if n_clutter:
            cr = rng.integers(0, cfg.n_bins, n_clutter)
            cc = rng.integers(0, cfg.n_beams, n_clutter)
            image[cr, cc] = np.maximum(image[cr, cc],
                                       cfg.clutter_level * rng.uniform(0.5, 1.0, n_clutter))
        image = gaussian_filter(image, (cfg.spread_bins, cfg.spread_beams)) * self.spread_gain
        if cfg.speckle:
            image *= rng.exponential(1.0, image.shape)
        if cfg.noise_level > 0:
            image += rng.rayleigh(cfg.noise_level / math.sqrt(math.pi / 2), image.shape)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)

    def message(self, image: np.ndarray) -> SonarImage:
        c = self.cfg
        return SonarImage(range_min_m=c.range_min_m, range_max_m=c.range_max_m, n_bins=c.n_bins,
                          n_beams=c.n_beams, bearings_rad=self.bearings_tuple,
                          image=image.tobytes())
