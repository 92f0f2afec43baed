"""The mission service on its own, fed envelopes: the goal it publishes, its states, and when it
says reached or failed."""

from __future__ import annotations

import numpy as np
import pytest

from vmnav.services.mission.core import Mission
from vmnav.services.mission.service import goals_of
from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import load_config
from vmnav.shared.errors import ConfigError
from vmnav.shared.messages import (
    Goal,
    GuidanceProgress,
    MissionState,
    PlannedPath,
    PoseEstimate,
    Truth,
)
from vmnav.shared.world import load_world

from .test_mission import POOL

GOAL = Goal(x_m=70.0, y_m=35.0, tolerance_m=2.0)
COV = (0.04, 0.0, 0.0, 0.0, 0.09, 0.0, 0.0, 0.0, 0.01)


def pose(x: float, y: float) -> Envelope:
    return Envelope.wrap(topics.SLAM_POSE, 0, PoseEstimate(x_m=x, y_m=y, yaw_rad=0.0,
                                                           covariance=COV))


def truth(x: float, y: float, collided: bool = False) -> Envelope:
    return Envelope.wrap(topics.SIM_TRUTH, 0, Truth(x_m=x, y_m=y, yaw_rad=0.0, u_mps=1.0,
                                                    v_mps=0.0, r_radps=0.0, collided=collided))


def progress(end: tuple[float, float], done: bool) -> Envelope:
    return Envelope.wrap(topics.PROGRESS, 0, GuidanceProgress(remaining_m=0.0 if done else 9.0,
                                                              done=done, path_end_xy=end))


def planner_failed(reason: str) -> Envelope:
    return Envelope.wrap(topics.PATH, 0, PlannedPath(replan=3, kind="none", waypoint=(0, 0),
                                                     path=(), reason=reason, failure="no_path"))


def statuses(outs):
    return [e.decode() for e in outs if e.topic == topics.STATUS]


def goals(outs):
    return [e.decode() for e in outs if e.topic == topics.GOAL]


def test_the_first_goal_goes_out_at_the_first_tick_then_a_status_every_tick():
    m = Mission("mission", [GOAL], "slam/pose")
    assert set(m.outputs) == {topics.GOAL, topics.STATUS}
    assert set(m.inputs) == {topics.SLAM_POSE, topics.SIM_TRUTH, topics.PATH, topics.PROGRESS}
    first = m.step(0, [])
    assert goals(first) == [GOAL]
    (status,) = statuses(first)
    assert status.state == MissionState.STARTING and status.state == "starting"
    assert status.distance_to_goal_m == -1.0 and status.uncertainty == -1.0
    again = m.step(100_000_000, [])
    assert goals(again) == [] and len(statuses(again)) == 1


def test_an_estimate_makes_it_run_and_sets_the_distance_to_goal_and_uncertainty():
    m = Mission("mission", [GOAL], "slam/pose")
    m.step(0, [])
    (status,) = statuses(m.step(1, [pose(70.0, 25.0)]))
    assert status.state == "running" and not status.terminal
    assert status.distance_to_goal_m == pytest.approx(10.0)
    assert status.uncertainty == pytest.approx(np.cbrt(0.04 * 0.09 * 0.01))


def test_distance_travelled_is_measured_on_the_truth():
    m = Mission("mission", [GOAL], "slam/pose")
    m.step(0, [truth(0.0, 0.0), truth(3.0, 4.0)])
    (status,) = statuses(m.step(1, [truth(3.0, 10.0)]))
    assert status.distance_m == pytest.approx(11.0)


def test_reached_when_guidance_is_done_with_a_path_to_the_goal_and_the_estimate_is_there():
    m = Mission("mission", [GOAL], "slam/pose")
    m.step(0, [])
    # done at a waypoint short of the goal: still running
    (s,) = statuses(m.step(1, [pose(50.0, 30.0), progress((50.0, 30.0), True)]))
    assert s.state == "running"
    # on the way along the last path: running
    (s,) = statuses(m.step(2, [pose(60.0, 33.0), progress((70.0, 35.0), False)]))
    assert s.state == "running"
    # guidance done but the estimate out of tolerance: running
    (s,) = statuses(m.step(3, [pose(67.0, 35.0), progress((70.0, 35.0), True)]))
    assert s.state == "running"
    (s,) = statuses(m.step(4, [pose(69.0, 35.5), progress((70.0, 35.0), True)]))
    assert s.state == MissionState.REACHED and s.terminal and s.reason == ""


def test_a_collision_fails_the_mission_and_says_where():
    m = Mission("mission", [GOAL], "slam/pose")
    m.step(0, [pose(10.0, 10.0)])
    (s,) = statuses(m.step(1, [truth(20.0, 21.0), truth(20.1, 21.0, collided=True)]))
    assert s.state == "failed" and s.terminal
    assert s.reason == "collided with a structure at (20.1, 21.0)"


def test_a_planner_that_gives_up_fails_the_mission_with_its_reason():
    m = Mission("mission", [GOAL], "slam/pose")
    m.step(0, [pose(10.0, 10.0)])
    (s,) = statuses(m.step(1, [planner_failed("no path to the goal")]))
    assert s.state == "failed" and s.reason == "planner: no path to the goal"


def test_a_terminal_state_stays_what_it_was():
    m = Mission("mission", [GOAL], "slam/pose")
    m.step(0, [pose(70.0, 35.0), progress((70.0, 35.0), True)])
    (s,) = statuses(m.step(1, [truth(70.0, 35.0, collided=True), planner_failed("late")]))
    assert s.state == "reached" and s.reason == ""


def test_several_goals_are_headed_for_one_after_the_other():
    second = Goal(x_m=10.0, y_m=35.0, tolerance_m=2.0)
    m = Mission("mission", [GOAL, second], "slam/pose")
    assert goals(m.step(0, [])) == [GOAL]
    outs = m.step(1, [pose(70.0, 35.0), progress((70.0, 35.0), True)])
    assert goals(outs) == [second]
    (s,) = statuses(outs)
    assert s.state == "running" and s.goal_index == 1
    assert s.distance_to_goal_m == pytest.approx(60.0)
    # guidance still done with the first goal's path: not the second goal
    (s,) = statuses(m.step(2, [pose(70.0, 35.0), progress((70.0, 35.0), True)]))
    assert s.state == "running"
    outs = m.step(3, [pose(11.0, 35.0), progress((10.0, 35.0), True)])
    assert goals(outs) == [] and statuses(outs)[0].state == "reached"
    assert statuses(outs)[0].goal_index == 1


def test_a_mission_without_goals_is_a_config_error():
    with pytest.raises(ConfigError, match="at least one goal"):
        Mission("mission", [], "slam/pose")


def test_the_goals_come_from_the_world_and_the_mission_config():
    world = load_world(POOL)
    planned = load_config(mission={"world": POOL, "route": "planner", "goal": 2}).mission
    assert goals_of(world, planned) == (Goal(x_m=70.0, y_m=35.0, tolerance_m=2.0),)
    tour = load_config(mission={"world": POOL, "route": "planner", "goals": [3, 1]}).mission
    assert [(g.x_m, g.y_m) for g in goals_of(world, tour)] == [(10.0, 35.0), (70.0, 10.0)]
    # a driven route ends where the route does: the exploration's last point, or goal N
    explore = load_config(mission={"world": POOL, "route": "explore"}).mission
    assert [(g.x_m, g.y_m) for g in goals_of(world, explore)] == [(20.0, 12.0)]
    line = load_config(mission={"world": POOL, "route": "goal1"}).mission
    assert [(g.x_m, g.y_m) for g in goals_of(world, line)] == [(70.0, 10.0)]
    with pytest.raises(ConfigError, match="needs mission.goal"):
        goals_of(world, load_config(mission={"world": POOL, "route": "planner"}).mission)
