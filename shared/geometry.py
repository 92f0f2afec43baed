"""Small planar geometry helpers every service uses."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Angle in [-pi, pi)."""
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def rotation(yaw: float) -> np.ndarray:
    """2x2 rotation from body to `map`."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])
