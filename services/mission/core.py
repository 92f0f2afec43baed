"""The mission service: heads the run for a sequence of goals, one after the other, and reports
how it is going.

inputs:  <pose source> (slam/pose or sim/truth: the estimate steered on), sim/truth (collisions
         and distance travelled, never the decision to arrive), planner/path (a planner that
         cannot go on), control/progress (guidance at the end of the path it follows)
outputs: mission/goal (each goal once, when it becomes the current one; the first at tick 0),
         mission/status (every tick)

States (`MissionState`): starting until there is an estimate, then running; reached once guidance
is done with a path that ends at the last goal and the estimate is within that goal's tolerance;
failed on a collision or when the planner gives up. A goal before the last, arrived at the same
way, hands over to the next one (mission/goal again, the status's `goal_index` one more). The run
ends after the tick whose status is terminal (shared/lockstep.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.errors import ConfigError
from vmnav.shared.messages import Goal, GuidanceProgress, MissionState, MissionStatus


class Mission:
    def __init__(self, name: str, goals: Sequence[Goal], pose_source: str) -> None:
        if not goals:
            raise ConfigError("a mission needs at least one goal")
        self.name, self.goals, self.pose_source = name, tuple(goals), pose_source
        self.inputs = tuple(dict.fromkeys(
            (pose_source, topics.SIM_TRUTH, topics.PATH, topics.PROGRESS)))
        self.outputs = (topics.GOAL, topics.STATUS)
        self.index = 0  # the current goal
        self.announced = -1  # the last goal published on mission/goal
        self.state, self.reason = MissionState.STARTING, ""
        self.distance_m = 0.0
        self._last_truth: np.ndarray | None = None
        self.estimate: np.ndarray | None = None  # x, y
        self.covariance: np.ndarray | None = None  # of the estimate, when its source has one
        self.progress: GuidanceProgress | None = None

    @property
    def goal(self) -> Goal:
        return self.goals[self.index]

    def _fail(self, reason: str) -> None:
        if not self.state.terminal:
            self.state, self.reason = MissionState.FAILED, reason

    def _read(self, env: Envelope) -> None:
        msg = env.decode()
        if env.topic == self.pose_source:
            self.estimate = np.array([msg.x_m, msg.y_m])
            if hasattr(msg, "covariance"):
                self.covariance = np.reshape(msg.covariance, (3, 3))
        if env.topic == topics.SIM_TRUTH:
            pos = np.array([msg.x_m, msg.y_m])
            if self._last_truth is not None:
                self.distance_m += float(np.hypot(*(pos - self._last_truth)))
            self._last_truth = pos
            if msg.collided:
                self._fail(f"collided with a structure at ({msg.x_m:.1f}, {msg.y_m:.1f})")
        elif env.topic == topics.PATH and msg.kind == "none":
            self._fail(f"planner: {msg.reason}")
        elif env.topic == topics.PROGRESS:
            self.progress = msg

    def _near_goal(self, xy: Sequence[float] | np.ndarray) -> bool:
        return float(np.hypot(xy[0] - self.goal.x_m, xy[1] - self.goal.y_m)) \
            <= self.goal.tolerance_m

    def _arrived(self) -> bool:
        """Guidance is done with a path that ends at the current goal, and the estimate is
        within the goal's tolerance of it."""
        p = self.progress
        return (p is not None and p.done and self._near_goal(p.path_end_xy)
                and self.estimate is not None and self._near_goal(self.estimate))

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            self._read(env)
        if not self.state.terminal and self.estimate is not None:
            self.state = MissionState.RUNNING
            if self._arrived():
                if self.index + 1 < len(self.goals):
                    self.index += 1
                else:
                    self.state = MissionState.REACHED
        out: list[Envelope] = []
        if self.announced < self.index and not self.state.terminal:
            out.append(Envelope.wrap(topics.GOAL, t_ns, self.goal))
            self.announced = self.index
        out.append(Envelope.wrap(topics.STATUS, t_ns, self.status()))
        return out

    def status(self) -> MissionStatus:
        to_goal = -1.0
        if self.estimate is not None:
            to_goal = math.hypot(self.estimate[0] - self.goal.x_m,
                                 self.estimate[1] - self.goal.y_m)
        uncertainty = -1.0
        if self.covariance is not None:
            uncertainty = float(np.cbrt(max(np.linalg.det(self.covariance), 0.0)))
        return MissionStatus(state=self.state, distance_m=self.distance_m,
                             distance_to_goal_m=to_goal, reason=self.reason,
                             uncertainty=uncertainty, goal_index=self.index)
