"""Toy controller: PD on position toward a fixed target; reports the mission status.

    F = k_p * (target - x) - k_d * v
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import ToyConfig
from vmnav.shared.messages import MissionStatus, Setpoint, Thrust, Timing, Truth
from vmnav.shared.wiring import RunContext


class ToyController:
    inputs = (topics.SIM_TRUTH,)

    def __init__(self, name: str, cfg: ToyConfig) -> None:
        self.name = name
        self.outputs = (topics.THRUST, topics.SETPOINT, topics.STATUS, topics.timing(name))
        self.target = np.array(cfg.target_xy_m, dtype=float)
        self.kp, self.kd, self.tol = cfg.gain_n_per_m, cfg.gain_ns_per_m, cfg.tolerance_m
        self.last: np.ndarray | None = None
        self.vel = np.zeros(2)
        self.distance_m = 0.0

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        wall0 = time.perf_counter()  # timing only: never steers behaviour
        for env in inbox:
            truth: Truth = env.decode()
            pos = np.array([truth.x_m, truth.y_m])
            if self.last is not None:
                self.distance_m += float(np.hypot(*(pos - self.last)))
            self.last, self.vel = pos, np.array([truth.u_mps, truth.v_mps])
        if self.last is None:
            status = MissionStatus(state="starting", distance_m=0.0,
                                   distance_to_goal_m=float(np.hypot(*self.target)))
            return [Envelope.wrap(topics.STATUS, t_ns, status)]
        error = self.target - self.last
        force = self.kp * error - self.kd * self.vel
        to_goal = float(np.hypot(*error))
        state = "reached" if to_goal <= self.tol else "running"
        desired = self.kp / max(self.kd, 1e-9) * error
        return [
            Envelope.wrap(topics.THRUST, t_ns, Thrust(surge_n=force[0], sway_n=force[1],
                                                      yaw_nm=0.0)),
            Envelope.wrap(topics.SETPOINT, t_ns, Setpoint(surge_mps=desired[0],
                                                          sway_mps=desired[1], yaw_rate_radps=0.0)),
            Envelope.wrap(topics.STATUS, t_ns, MissionStatus(
                state=state, distance_m=self.distance_m, distance_to_goal_m=to_goal)),
            Envelope.wrap(topics.timing(self.name), t_ns,
                          Timing(name="step", wall_s=time.perf_counter() - wall0)),
        ]


def make(name: str, ctx: RunContext) -> ToyController:
    return ToyController(name, ctx.config.toy)
