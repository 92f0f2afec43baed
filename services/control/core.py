"""The guidance and control service: pure pursuit along the current path on the configured pose
source, velocity PIDs on DVL and IMU feedback.

inputs:  <pose source> (slam/pose or sim/truth), sensors/dvl, sensors/imu, planner/path
outputs: control/setpoint, control/thrust (every tick), control/progress (every tick it steers:
         how far along the path it is, and whether it is at its end)

Whether the run has reached its goal or failed is the mission service's decision
(services/mission), from control/progress among others; the run ends after the tick that says so.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vmnav.services.control.guidance import PurePursuit
from vmnav.services.control.pid import VelocityPid
from vmnav.shared import topics
from vmnav.shared.bus import NS_PER_S, Envelope
from vmnav.shared.messages import GuidanceProgress, Setpoint, Thrust


class Control:
    def __init__(self, name: str, pose_source: str, route: np.ndarray, guidance: PurePursuit,
                 pid: VelocityPid, tick_s: float) -> None:
        self.name = name
        self.pose_source = pose_source
        self.inputs = tuple(dict.fromkeys((pose_source, topics.DVL, topics.IMU, topics.PATH)))
        self.outputs = (topics.SETPOINT, topics.THRUST, topics.PROGRESS)
        self.guidance, self.pid = guidance, pid
        self.guidance.set_path(route)
        self.tick_s = tick_s
        self.pose: np.ndarray | None = None  # x, y, yaw
        self.uv = np.zeros(2)
        self.yaw_rate = 0.0

    def _read(self, env: Envelope) -> None:
        msg = env.decode()
        if env.topic == self.pose_source:
            self.pose = np.array([msg.x_m, msg.y_m, msg.yaw_rad])
        elif env.topic == topics.DVL:
            self.uv = np.array([msg.u_mps, msg.v_mps])
        elif env.topic == topics.IMU:
            self.yaw_rate = msg.yaw_rate_radps
        elif env.topic == topics.PATH and msg.kind != "none":  # "none": the mission fails
            self.guidance.set_path(np.array(msg.path))

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            self._read(env)
        out: list[Envelope] = []
        reference = np.zeros(3)
        if self.pose is not None:
            cmd = self.guidance.command(*self.pose)
            reference = np.array([cmd.surge_mps, 0.0, cmd.yaw_rate_radps])
            end = self.guidance.points[-1]
            out.append(Envelope.wrap(topics.PROGRESS, t_ns, GuidanceProgress(
                remaining_m=cmd.remaining_m, done=cmd.done,
                path_end_xy=(float(end[0]), float(end[1])))))
        measured = np.array([self.uv[0], self.uv[1], self.yaw_rate])
        tau = self.pid.update(reference, measured, self.tick_s)
        return [
            Envelope.wrap(topics.SETPOINT, t_ns, Setpoint(
                surge_mps=reference[0], sway_mps=reference[1], yaw_rate_radps=reference[2])),
            Envelope.wrap(topics.THRUST, t_ns, Thrust(surge_n=tau[0], sway_n=tau[1],
                                                      yaw_nm=tau[2])),
            *out,
        ]


def tick_seconds(tick_ns: int) -> float:
    return tick_ns / NS_PER_S
