"""Guidance and control on their own, fed envelopes: what they publish each tick, and the
progress along the path that the mission service decides arrival from."""

from __future__ import annotations

from vmnav.services.control.service import make
from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import load_config
from vmnav.shared.messages import PlannedPath, Truth
from vmnav.shared.wiring import RunContext

from .test_mission import POOL


def control(route: str = "goal1"):
    cfg = load_config(mission={"world": POOL, "route": route, "goal": 2},
                      control={"pose_source": "sim/truth"})
    return make(name="control", ctx=RunContext("t", cfg, ("sim", "mission", "control")))


def truth(x: float, y: float, yaw: float = 0.0) -> Envelope:
    return Envelope.wrap(topics.SIM_TRUTH, 0, Truth(x_m=x, y_m=y, yaw_rad=yaw, u_mps=0.0,
                                                    v_mps=0.0, r_radps=0.0))


def by_topic(outs):
    return {e.topic: e.decode() for e in outs}


def test_control_publishes_no_mission_topic():
    c = control()
    assert set(c.outputs) == {topics.SETPOINT, topics.THRUST, topics.PROGRESS}
    assert topics.GOAL not in c.outputs and topics.STATUS not in c.outputs


def test_without_a_pose_it_holds_still_and_reports_no_progress():
    out = by_topic(control().step(0, []))
    assert set(out) == {topics.SETPOINT, topics.THRUST}
    assert out[topics.SETPOINT].surge_mps == 0.0


def test_progress_along_the_route_to_its_end():
    c = control()  # goal1: straight from the start (10, 10) to (70, 10)
    out = by_topic(c.step(0, [truth(10.0, 10.0)]))
    p = out[topics.PROGRESS]
    assert not p.done and p.path_end_xy == (70.0, 10.0)
    assert 55.0 < p.remaining_m <= 60.0 and out[topics.SETPOINT].surge_mps > 0
    for k, x in enumerate(range(12, 70, 2), start=1):  # progress is searched ahead, step by step
        p = by_topic(c.step(k, [truth(float(x), 10.2)]))[topics.PROGRESS]
        assert not p.done
    p = by_topic(c.step(k + 1, [truth(69.5, 10.2)]))[topics.PROGRESS]
    assert p.done and p.path_end_xy == (70.0, 10.0) and p.remaining_m < 1.0


def test_a_new_path_is_followed_and_a_failed_replan_is_not():
    c = control("planner")
    assert by_topic(c.step(0, [truth(10.0, 10.0)]))[topics.PROGRESS].path_end_xy == (10.0, 10.0)
    path = PlannedPath(replan=1, kind="sd", waypoint=(30.0, 10.0),
                       path=((10.0, 10.0), (30.0, 10.0)))
    p = by_topic(c.step(1, [Envelope.wrap(topics.PATH, 0, path)]))[topics.PROGRESS]
    assert p.path_end_xy == (30.0, 10.0) and not p.done
    none = PlannedPath(replan=2, kind="none", waypoint=(0.0, 0.0), path=(), reason="no path")
    p = by_topic(c.step(2, [Envelope.wrap(topics.PATH, 0, none)]))[topics.PROGRESS]
    assert p.path_end_xy == (30.0, 10.0)
