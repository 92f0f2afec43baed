"""The guidance and control service: pure pursuit along the current path on the configured pose
source, velocity PIDs on DVL and IMU feedback, and the mission supervisor.

inputs:  <pose source> (slam/pose or sim/truth), sensors/dvl, sensors/imu, planner/path,
         sim/truth (supervision only: collisions and distance travelled, never steering unless
         it is the configured pose source)
outputs: control/setpoint, control/thrust, mission/goal (once), mission/status (every tick)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from vmnav.services.control.guidance import PurePursuit
from vmnav.services.control.pid import VelocityPid
from vmnav.shared import topics
from vmnav.shared.bus import NS_PER_S, Envelope
from vmnav.shared.messages import Goal, MissionStatus, Setpoint, Thrust


class Supervisor:
    """Tracks distance travelled (truth) and decides when the mission has ended."""

    def __init__(self, goal_xy: tuple[float, float], tolerance_m: float) -> None:
        self.goal = np.asarray(goal_xy, dtype=float)
        self.tolerance = tolerance_m
        self.distance_m = 0.0
        self._last: np.ndarray | None = None
        self.state, self.reason = "starting", ""

    def on_truth(self, x: float, y: float, collided: bool) -> None:
        pos = np.array([x, y])
        if self._last is not None:
            self.distance_m += float(np.hypot(*(pos - self._last)))
        self._last = pos
        if collided and self.state not in ("reached", "failed"):
            self.state, self.reason = "failed", f"collided with a structure at ({x:.1f}, {y:.1f})"

    def on_planner_failed(self, reason: str) -> None:
        if self.state not in ("reached", "failed"):
            self.state, self.reason = "failed", f"planner: {reason}"

    def on_guidance(self, done: bool, path_end: np.ndarray, estimate: np.ndarray) -> None:
        if self.state in ("reached", "failed"):
            return
        self.state = "running"
        at_goal = float(np.hypot(*(estimate - self.goal))) <= self.tolerance
        if done and at_goal and float(np.hypot(*(path_end - self.goal))) <= self.tolerance:
            self.state = "reached"

    def status(self, estimate: np.ndarray | None,
               covariance: np.ndarray | None = None) -> MissionStatus:
        to_goal = float(np.hypot(*(estimate - self.goal))) if estimate is not None else math.nan
        uncertainty = float(np.cbrt(max(np.linalg.det(covariance), 0.0))) \
            if covariance is not None else -1.0
        return MissionStatus(state=self.state, distance_m=self.distance_m,
                             distance_to_goal_m=to_goal if not math.isnan(to_goal) else -1.0,
                             reason=self.reason, uncertainty=uncertainty)


class Control:
    def __init__(self, name: str, pose_source: str, route: np.ndarray, guidance: PurePursuit,
                 pid: VelocityPid, supervisor: Supervisor, tick_s: float) -> None:
        self.name = name
        self.pose_source = pose_source
        self.inputs = tuple(dict.fromkeys(
            (pose_source, topics.DVL, topics.IMU, topics.PATH, topics.SIM_TRUTH)))
        self.outputs = (topics.SETPOINT, topics.THRUST, topics.GOAL, topics.STATUS)
        self.guidance, self.pid, self.supervisor = guidance, pid, supervisor
        self.guidance.set_path(route)
        self.tick_s = tick_s
        self.pose: np.ndarray | None = None  # x, y, yaw
        self.covariance: np.ndarray | None = None  # of the pose, when the source has one
        self.uv = np.zeros(2)
        self.yaw_rate = 0.0
        self.started = False

    def _read(self, env: Envelope) -> None:
        msg = env.decode()
        if env.topic == self.pose_source:
            self.pose = np.array([msg.x_m, msg.y_m, msg.yaw_rad])
            if hasattr(msg, "covariance"):
                self.covariance = np.reshape(msg.covariance, (3, 3))
        if env.topic == topics.SIM_TRUTH:
            self.supervisor.on_truth(msg.x_m, msg.y_m, msg.collided)
        elif env.topic == topics.DVL:
            self.uv = np.array([msg.u_mps, msg.v_mps])
        elif env.topic == topics.IMU:
            self.yaw_rate = msg.yaw_rate_radps
        elif env.topic == topics.PATH:
            if msg.kind == "none":
                self.supervisor.on_planner_failed(msg.reason)
            else:
                self.guidance.set_path(np.array(msg.path))

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            self._read(env)
        out: list[Envelope] = []
        if not self.started:
            self.started = True
            goal = self.supervisor.goal
            out.append(Envelope.wrap(topics.GOAL, t_ns, Goal(
                x_m=float(goal[0]), y_m=float(goal[1]), tolerance_m=self.supervisor.tolerance)))
        reference = np.zeros(3)
        if self.pose is not None and self.supervisor.state in ("starting", "running"):
            cmd = self.guidance.command(*self.pose)
            self.supervisor.on_guidance(cmd.done, self.guidance.points[-1], self.pose[:2])
            if self.supervisor.state == "running":
                reference = np.array([cmd.surge_mps, 0.0, cmd.yaw_rate_radps])
        measured = np.array([self.uv[0], self.uv[1], self.yaw_rate])
        tau = self.pid.update(reference, measured, self.tick_s)
        if self.supervisor.state in ("reached", "failed"):
            tau = np.zeros(3)
        out += [
            Envelope.wrap(topics.SETPOINT, t_ns, Setpoint(
                surge_mps=reference[0], sway_mps=reference[1], yaw_rate_radps=reference[2])),
            Envelope.wrap(topics.THRUST, t_ns, Thrust(surge_n=tau[0], sway_n=tau[1],
                                                      yaw_nm=tau[2])),
            Envelope.wrap(topics.STATUS, t_ns, self.supervisor.status(
                None if self.pose is None else self.pose[:2], self.covariance)),
        ]
        return out


def tick_seconds(tick_ns: int) -> float:
    return tick_ns / NS_PER_S
