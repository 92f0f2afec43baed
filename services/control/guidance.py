"""Pure-pursuit guidance along a polyline (Coulter, "Implementation of the Pure Pursuit Path
Tracking Algorithm", CMU-RI-TR-92-01, 1992).

The vehicle tracks a point `lookahead_m` ahead, along the path, of its progress: the arc length
of the closest path point, searched forward only so that a path that passes near itself is
followed in order. Curvature to the target is kappa = 2 sin(alpha) / L, alpha the bearing of the
target off the bow; the yaw-rate command is U * kappa, saturated. The surge command slows down
when the target is off the bow and over the last `slow_down_m` of the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vmnav.shared.geometry import arc_lengths, segment_lengths, wrap_angle


@dataclass(frozen=True)
class GuidanceCommand:
    surge_mps: float
    yaw_rate_radps: float
    remaining_m: float
    done: bool


class PurePursuit:
    def __init__(self, cruise_speed_mps: float, lookahead_m: float, max_yaw_rate_radps: float,
                 slow_down_m: float, tolerance_m: float) -> None:
        self.speed, self.lookahead = cruise_speed_mps, lookahead_m
        self.max_rate, self.slow_down, self.tolerance = max_yaw_rate_radps, slow_down_m, tolerance_m
        self.set_path(np.zeros((1, 2)))

    def set_path(self, waypoints: np.ndarray) -> None:
        """A new path; progress restarts at its beginning."""
        self.points = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        self.seg_len = segment_lengths(self.points)
        self.cum = arc_lengths(self.points)
        self.length = float(self.cum[-1])
        self.progress = 0.0

    def point_at(self, s: float) -> np.ndarray:
        s = min(max(s, 0.0), self.length)
        i = int(np.searchsorted(self.cum, s, side="right") - 1)
        i = min(i, len(self.seg_len) - 1)
        if i < 0 or self.seg_len[i] == 0:
            return self.points[min(max(i, 0) + 1, len(self.points) - 1)]
        f = (s - self.cum[i]) / self.seg_len[i]
        return self.points[i] + f * (self.points[i + 1] - self.points[i])

    def _advance(self, pos: np.ndarray) -> None:
        """Move progress to the closest point within the window ahead of it."""
        window_end = self.progress + 3.0 * self.lookahead
        best_s, best_d = self.progress, math.inf
        for i in range(len(self.seg_len)):
            s0, s1 = self.cum[i], self.cum[i + 1]
            if s1 < self.progress or s0 > window_end or self.seg_len[i] == 0:
                continue
            a, b = self.points[i], self.points[i + 1]
            f = float(np.clip(np.dot(pos - a, b - a) / self.seg_len[i] ** 2, 0.0, 1.0))
            s = min(max(s0 + f * self.seg_len[i], self.progress), window_end)
            d = float(np.hypot(*(self.point_at(s) - pos)))
            if d < best_d:
                best_s, best_d = s, d
        self.progress = best_s

    def command(self, x: float, y: float, yaw: float) -> GuidanceCommand:
        pos = np.array([x, y])
        if len(self.seg_len) == 0:
            return GuidanceCommand(0.0, 0.0, 0.0, True)
        self._advance(pos)
        end = self.points[-1]
        to_end = float(np.hypot(*(end - pos)))
        remaining = self.length - self.progress
        if remaining <= self.lookahead and to_end <= self.tolerance:
            return GuidanceCommand(0.0, 0.0, to_end, True)
        target = self.point_at(self.progress + self.lookahead)
        alpha = wrap_angle(math.atan2(target[1] - y, target[0] - x) - yaw)
        distance = max(float(np.hypot(*(target - pos))), 1e-6)
        speed = self.speed * max(0.0, math.cos(alpha))
        if self.slow_down > 0:
            speed *= min(1.0, max(0.25, (remaining + to_end) / 2 / self.slow_down))
        rate = 2.0 * max(speed, 0.3 * self.speed) * math.sin(alpha) / distance
        if abs(alpha) > math.pi / 2:  # target behind: turn toward it at full rate
            rate = math.copysign(self.max_rate, alpha)
        rate = float(np.clip(rate, -self.max_rate, self.max_rate))
        return GuidanceCommand(speed, rate, remaining, False)
