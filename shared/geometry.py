"""Small planar geometry helpers every service uses."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Angle in [-pi, pi)."""
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """`wrap_angle` of every element."""
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def rotation(yaw: float) -> np.ndarray:
    """2x2 rotation from body to `map`."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def segment_lengths(path: np.ndarray) -> np.ndarray:
    """Length in metres of each segment of a polyline (N, 2): N - 1 values."""
    d = np.diff(np.asarray(path, dtype=float).reshape(-1, 2), axis=0)
    return np.hypot(d[:, 0], d[:, 1])


def arc_lengths(path: np.ndarray) -> np.ndarray:
    """Arc length in metres from the polyline's first vertex to each of its N vertices."""
    return np.concatenate([[0.0], np.cumsum(segment_lengths(path))])


def polyline_length(path: np.ndarray) -> float:
    """Total length of a polyline (N, 2) in metres; 0 for fewer than two vertices."""
    return float(segment_lengths(path).sum())


def covariance_to_map(yaw_rad: float | np.ndarray, body_cov: np.ndarray) -> np.ndarray:
    """Pose covariance (x, y, yaw) from the body frame (GTSAM's Pose2 convention) to `map`:
    R Sigma R^T with R the heading's rotation of x, y and yaw left as it is. `yaw_rad` may be
    one heading with a (3, 3) covariance or N headings with (N, 3, 3) covariances."""
    yaw = np.asarray(yaw_rad, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((*yaw.shape, 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R @ body_cov @ np.swapaxes(R, -1, -2)
