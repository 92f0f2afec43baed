"""Smallest-of cell-averaging CFAR (SOCA-CFAR) along range, per beam.

For the cell under test at bin i, the noise is estimated on each side from `training` cells
beyond `guard` cells; SOCA takes the smaller of the two means (so that a wall beside the cell does
not mask it). The cell is a detection when its intensity exceeds alpha times that estimate and the
intensity floor, with the cell-averaging factor for N training cells (Richards, Fundamentals of
Radar Signal Processing, 2005, Sec. 7.3):

    alpha = N * (Pfa^(-1/N) - 1)
"""

from __future__ import annotations

import numpy as np


def cfar_alpha(training: int, false_alarm_rate: float) -> float:
    return training * (false_alarm_rate ** (-1.0 / training) - 1.0)


def soca_cfar(image: np.ndarray, training: int, guard: int, false_alarm_rate: float,
              floor: float) -> np.ndarray:
    """Boolean detections, same shape as `image` (range bins x beams)."""
    img = image.astype(np.float64)
    n_bins = img.shape[0]
    csum = np.vstack([np.zeros((1, img.shape[1])), np.cumsum(img, axis=0)])
    i = np.arange(n_bins)

    def window_mean(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.clip(lo, 0, n_bins), np.clip(hi, 0, n_bins)
        count = (hi - lo)[:, None]
        total = csum[hi] - csum[lo]
        return np.where(count > 0, total / np.maximum(count, 1), np.inf), count

    lead, n_lead = window_mean(i - guard - training, i - guard)
    lag, n_lag = window_mean(i + guard + 1, i + guard + 1 + training)
    noise = np.minimum(lead, lag)
    alpha = cfar_alpha(training, false_alarm_rate)
    return (img > alpha * noise) & (img >= floor) & np.isfinite(noise)
