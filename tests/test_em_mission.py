"""An EM mission end to end on the fixture world: it reaches its goal under both runners with
identical digests, and `vmnav replan --planner em` reproduces its decisions. Slow (EM scores
every candidate by belief propagation; several minutes on 2 cores): CI runs it with `-m slow`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vmnav.shared import topics
from vmnav.shared.recording import iter_envelopes, payload_digest
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import run_cli
from .test_mission import mission_config, prior  # noqa: F401  (the module's prior fixture)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def em_missions(prior, tmp_path_factory):  # noqa: F811
    tmp = tmp_path_factory.mktemp("em")
    # EM detours (1.1-2.3x SD's distance on the built-in pairs): since the route is joined at
    # the farthest milestone the vehicle reaches, this one reaches its goal after about 410 s
    cfg = mission_config(prior, 1, "em", sim_s=600.0)
    return {runner: (launch("mission", graph("mission"), cfg, runner, tmp / f"{runner}.mcap"),
                     tmp / f"{runner}.mcap") for runner in ("inproc", "zenoh")}


def test_em_mission_reaches_its_goal_identically_under_both_runners(em_missions):
    for result, _ in em_missions.values():
        assert result.status is not None and result.status.state == "reached"
    assert payload_digest(em_missions["inproc"][1]) == payload_digest(em_missions["zenoh"][1])
    path = em_missions["inproc"][1]
    replans = [e.decode() for e in iter_envelopes(path) if e.topic == topics.CANDIDATES]
    assert replans and all(c.strategy == "em" for c in replans)
    # near the goal, with the clearance grown by the uncertainty, a replan may offer no revisit
    assert sum(len(c.candidates) > 1 for c in replans) >= len(replans) // 2  # a real choice
    for c in replans:
        u = [k.utility for k in c.candidates]
        assert c.chosen == int(np.argmax(u))
        for k in c.candidates:
            assert k.utility == pytest.approx(-k.uncertainty - 3.0 * k.length_m)
    # EM subscribed to the graph, and timed its evaluations (wall and CPU)
    names = {e.decode().name for e in iter_envelopes(path) if e.topic == topics.timing("planner")}
    assert {"utility", "utility_cpu"} <= names


def test_replan_reproduces_the_em_decisions(em_missions, tmp_path):
    _, path = em_missions["zenoh"]
    out = tmp_path / "again.mcap"
    proc = run_cli("replan", str(path), "--planner", "em", "--out", str(out), "--json",
                   timeout=900, check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["identical"] and summary["same"] == summary["replans"] >= 2
    recorded = [e.payload for e in iter_envelopes(path) if e.topic == topics.PATH]
    again = [e.payload for e in iter_envelopes(out) if e.topic == topics.PATH]
    assert again == recorded
