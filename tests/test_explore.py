"""An exploration of a small fixture world with SLAM in the loop, end to end under both runners."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from vmnav.services.slam.backend import X, rebuild
from vmnav.shared import graph_feed, occupancy_feed, topics
from vmnav.shared.analysis import slam_report
from vmnav.shared.config import load_config
from vmnav.shared.messages import OccupancyGrid, PoseGraph
from vmnav.shared.prior import load_prior, read_exploration
from vmnav.shared.recording import inspect, iter_envelopes, payload_digest
from vmnav.shared.runs import launch
from vmnav.shared.wiring import RunContext, build, graph

from .conftest import run_cli

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")


def explore(path: Path, runner: str, sim_s: float = 90.0, **slam):
    cfg = load_config(run={"max_sim_time_s": sim_s}, mission={"world": POOL},
                      control={"pose_source": "slam/pose"}, slam=slam)
    return launch("explore", graph("explore"), cfg, runner, path)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("explore")
    for runner in ("inproc", "zenoh"):
        explore(tmp / f"{runner}.mcap", runner)
    return tmp


def test_slam_consumes_sensors_only():
    cfg = load_config(mission={"world": POOL})
    slam = build("slam", RunContext("t", cfg, ("slam",), None, {}))
    assert set(slam.inputs) == {topics.DVL, topics.IMU, topics.SONAR}


def test_exploration_is_identical_under_both_runners(runs):
    assert payload_digest(runs / "inproc.mcap") == payload_digest(runs / "zenoh.mcap")


def test_exploration_publishes_pose_graph_scans_and_map(runs):
    path = runs / "zenoh.mcap"
    counts = {c.topic: c.count for c in inspect(path).channels}
    assert counts["slam/pose"] >= 890  # every tick once the first keyframe exists
    # the graph and the map once per keyframe: whole every 20th (the graph also when most of it
    # changed)
    keyframes = counts["slam/scan"]
    assert counts["slam/graph"] + counts.get("slam/graph_patch", 0) == keyframes > 15
    assert counts["slam/occupancy"] + counts["slam/occupancy_patch"] == keyframes
    assert counts["slam/occupancy"] >= 2 and counts["slam/graph"] >= 2
    graph_msg: PoseGraph = graph_feed.last(iter_envelopes(path))[0]
    assert len(graph_msg.keys) == keyframes
    g, values = rebuild(graph_msg)
    assert g.size() == len(graph_msg.factors) and values.size() == len(graph_msg.keys)
    grid: OccupancyGrid = read_exploration(path, scans=False).occupancy
    assert (grid.occupancy >= 50).sum() > 20 and (grid.occupancy == -1).any()
    report = slam_report(path)
    assert report.keyframes == len(graph_msg.keys)
    assert report.slam_rmse_m < 5.0 and np.isfinite(report.mean_nees)


def test_patched_graph_and_occupancy_are_the_whole_ones_at_every_keyframe_in_fewer_bytes(
        tmp_path):
    # the same exploration with the whole graph and grid at every keyframe: every consumer's
    # graph and map (the patches followed) are the same at every keyframe, and so is
    # everything else SLAM says. The pool's 30 keyframes are all recent ones (their marginals
    # recomputed at every keyframe), which makes every graph whole: with 5 recent ones, the
    # graphs are patches after the first ten
    explore(tmp_path / "patched.mcap", "inproc", marginals_recent=5)
    explore(tmp_path / "whole.mcap", "inproc", occupancy_whole_every=1, graph_whole_every=1,
            marginals_recent=5)
    counts = {c.topic: c.count for c in inspect(tmp_path / "patched.mcap").channels}
    assert counts["slam/graph_patch"] > 10 and counts["slam/occupancy_patch"] > 10, counts

    def held(path, feed):
        now, out, size = None, [], 0
        for env in iter_envelopes(path):
            if env.topic in feed.TOPICS:
                now = feed.follow(now, env)
                out.append((env.stamp_ns, now))
                size += len(env.payload)
        return out, size

    (patched, patched_bytes), (whole, whole_bytes) = (
        held(p, occupancy_feed) for p in (tmp_path / "patched.mcap", tmp_path / "whole.mcap"))
    assert len(patched) == len(whole) > 15
    for (_, a), (_, b) in zip(patched, whole, strict=True):
        assert a.stamp_ns == b.stamp_ns and a.origin_xy == b.origin_xy
        np.testing.assert_array_equal(a.occupancy, b.occupancy)
    # the pool is small: a keyframe's window (the sonar's 30 m fan) is half its map or more,
    # and the first dozen messages are whole (0.48 measured; a marina goal-1 mission: 0.08)
    assert patched_bytes < 0.6 * whole_bytes, (patched_bytes, whole_bytes)

    (patched, patched_bytes), (whole, whole_bytes) = (
        held(p, graph_feed) for p in (tmp_path / "patched.mcap", tmp_path / "whole.mcap"))
    assert len(patched) == len(whole) > 15
    for (ta, a), (tb, b) in zip(patched, whole, strict=True):
        assert ta == tb and a == b and a.encode() == b.encode()
    assert patched_bytes < 0.5 * whole_bytes, (patched_bytes, whole_bytes)

    def said(path, wanted=(topics.SLAM_POSE, topics.SLAM_SCAN)):
        return [(e.topic, e.stamp_ns, e.payload) for e in iter_envelopes(path)
                if e.topic in wanted]

    assert said(tmp_path / "patched.mcap") == said(tmp_path / "whole.mcap")


def test_published_marginals_are_those_of_the_published_graph(tmp_path):
    # SLAM recomputes only recent marginals after a keyframe without loop closures: the older
    # ones it publishes must still be the graph's (here 10 recent of the run's 29; with 3 the
    # oldest heading variances are 10 % off)
    explore(tmp_path / "m.mcap", "inproc", marginals_recent=10)
    msg: PoseGraph = graph_feed.last(iter_envelopes(tmp_path / "m.mcap"))[0]
    g, values = rebuild(msg)
    marginals = gtsam.Marginals(g, values)
    for key, cov in zip(msg.keys, msg.covariances, strict=True):
        exact = marginals.marginalCovariance(X(key))
        np.testing.assert_allclose(np.reshape(cov, (3, 3)), exact, rtol=0.02,
                                   atol=1e-3 * np.abs(exact).max())


def test_explore_command_reports_slam_against_truth(tmp_path):
    proc = run_cli("explore", POOL, "--runner", "inproc", "--max-sim-time", "40", "--out",
                   str(tmp_path / "e.mcap"), "--json", timeout=300, check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("keyframes", "loops_accepted", "loops_rejected", "slam_rmse_m",
                "dead_reckoning_rmse_m", "mean_nees", "worst_loop_error_m"):
        assert key in summary
    assert summary["keyframes"] > 5


def test_loop_search_spread_over_ticks_finds_what_it_finds_at_once(runs):
    # SLAM verifies a keyframe's loop candidates one stage per tick until the next keyframe;
    # the graph does not change in between, so running every stage at the keyframe instead
    # must publish the very same graphs, scans and maps
    from vmnav.shared.offline import rerun

    path = runs / "inproc.mcap"

    def published(spread: bool):
        # SLAM again on the recorded sensors, searching wider so that the short run has
        # candidates
        cfg = load_config(run={"max_sim_time_s": 90.0}, mission={"world": POOL},
                          slam={"loop_search_radius_m": 40.0, "loop_min_separation": 5,
                                "loop_spread_over_ticks": spread})
        outs = [(e.topic, e.payload)
                for e in rerun(path, "slam", RunContext("t", cfg, ("slam",), None, {}))]
        stages = sum(1 for topic, payload in outs if topic == topics.timing("slam")
                     and json.loads(payload)["name"] == "loop")
        return [o for o in outs if not topics.is_timing(o[0])], stages

    sliced, stages = published(True)
    assert stages > 20  # the fixture's route closes its loop: there is work to spread
    whole, stages = published(False)
    assert stages == 0
    assert [o for o in whole if o[0] in graph_feed.TOPICS] == [
        o for o in sliced if o[0] in graph_feed.TOPICS]
    assert whole == sliced


LAPS = str(Path(__file__).parent / "fixtures" / "pool-laps.toml")


@pytest.fixture(scope="module")
def laps_run(tmp_path_factory):
    # the basin driven a lap and a half: the second pass revisits the first in its heading
    path = tmp_path_factory.mktemp("laps") / "laps.mcap"
    cfg = load_config(run={"max_sim_time_s": 400.0}, mission={"world": LAPS},
                      control={"pose_source": "slam/pose"})
    return path, launch("explore", graph("explore"), cfg, "inproc", path)


def test_an_exploration_with_a_revisit_closes_loops_and_beats_dead_reckoning(laps_run):
    path, result = laps_run
    assert result.status is not None and result.status.state == "reached"
    report = slam_report(path)
    assert report.loops_accepted >= 3
    assert report.worst_loop_error_m < 1.0  # along what each loop measures
    assert report.graph_rmse_m < report.dead_reckoning_rmse_m
    # after the best rigid fit no error is larger than before it, and the graph's shape is
    # better than dead reckoning's
    assert report.graph_ate_m <= report.graph_rmse_m
    assert report.dead_reckoning_ate_m <= report.dead_reckoning_rmse_m
    assert report.graph_ate_m < report.dead_reckoning_ate_m
    assert abs(report.anchor_heading_error_deg) < 3.0


def test_old_marginals_after_a_loop_closure_are_recomputed_over_the_ticks_after_it(laps_run):
    # after a loop closure SLAM recomputes the recent marginals at once and the older ones a
    # few per tick: until its turn a keyframe keeps its marginal from before the loop; when the
    # pass ends, within ceil(old / per tick) ticks, every marginal is iSAM2's
    from vmnav.shared.offline import feed_of

    recent, per_tick = 3, 2
    cfg = load_config(run={"max_sim_time_s": 400.0}, mission={"world": LAPS},
                      slam={"marginals_recent": recent, "marginals_per_tick": per_tick})
    slam = build("slam", RunContext("t", cfg, ("slam",), None, {}))
    feed = feed_of(laps_run[0], tuple(slam.inputs), cfg.run.tick_ns, "slam")
    passes, converged, budget, used, keyframes_at_loop = 0, 0, 0, 0, 0
    graph = None  # as a subscriber holds it
    for t in feed.ticks:
        loops = sum(f.kind == "loop" for f in slam.backend.factors)
        before = dict(slam.marginals)
        keyframes = len(slam.keyframes)
        outs = slam.step(t, feed.inboxes.get(t, []))
        for env in outs:
            if env.topic in graph_feed.TOPICS:
                graph = graph_feed.follow(graph, env)
        if sum(f.kind == "loop" for f in slam.backend.factors) > loops:
            old = len(slam.keyframes) - 1 - recent
            assert slam.marginals_pending
            # published as they were before the loop, but for those loop closure has read
            # since (recomputed then)
            kept = [key for key in range(old) if slam.marginals[key] is before[key]]
            assert kept
            for key in set(range(old)) - set(kept):
                np.testing.assert_allclose(slam.marginals[key], slam.backend.marginal(key),
                                           rtol=1e-9, atol=1e-12)
            for key in kept:
                np.testing.assert_array_equal(np.reshape(graph.covariances[key], (3, 3)),
                                              before[key])
            passes += budget == 0
            # ticks between keyframes it may take (a loop during a pass queues another pass)
            budget += math.ceil(old / per_tick)
            keyframes_at_loop = len(slam.keyframes)
        elif len(slam.keyframes) == keyframes and budget:
            used += 1
            assert any(e.topic == topics.timing("slam") and
                       json.loads(e.payload)["name"] == "marginals" for e in outs)
            if not slam.marginals_pending:
                assert used <= budget
                if len(slam.keyframes) == keyframes_at_loop:  # the graph unchanged since
                    converged += 1
                    for key, cov in slam.marginals.items():
                        np.testing.assert_allclose(cov, slam.backend.marginal(key), rtol=1e-9,
                                                   atol=1e-12)
                budget = used = 0
    assert passes >= 1 and converged >= 1


def test_a_loop_closure_moves_the_map_over_the_ticks_after_it_and_then_publishes_it(laps_run):
    # a loop closure that moves more submaps than the budget of placements per tick moves them
    # over the ticks after its keyframe: no tick does more than the budget, the map a
    # subscriber holds meanwhile is the one from before the closure, and once they are done it
    # is, to the cell, the map that moving them all at the keyframe gives; the graphs and scans
    # are the same either way
    from vmnav.shared.offline import feed_of

    def run(budget: int):
        cfg = load_config(run={"max_sim_time_s": 400.0}, mission={"world": LAPS},
                          slam={"occupancy_placements_per_tick": budget})
        slam = build("slam", RunContext("t", cfg, ("slam",), None, {}))
        feed = feed_of(laps_run[0], tuple(slam.inputs), cfg.run.tick_ns, "slam")
        held, maps, others, deferred, off_keyframe = None, {}, [], 0, 0
        for t in feed.ticks:
            keyframes, queued = len(slam.keyframes), slam.occupancy.queued
            outs = slam.step(t, feed.inboxes.get(t, []))
            grids = [e for e in outs if e.topic in occupancy_feed.TOPICS]
            if len(slam.keyframes) == keyframes:
                assert queued - slam.occupancy.queued <= budget  # this tick's placements
                off_keyframe += len(grids)
                assert len(grids) == (queued > 0 and not slam.occupancy.pending)
            else:
                deferred += slam.occupancy.pending
            for env in grids:
                held = occupancy_feed.follow(held, env)
            if not slam.occupancy.pending:  # the map of the keyframes so far, all placed
                maps[len(slam.keyframes)] = held
            others += [(e.topic, e.payload) for e in outs if e.topic in (
                *graph_feed.TOPICS, topics.SLAM_SCAN)]
        return maps, others, deferred, off_keyframe

    at_once, others, deferred, off = run(0)
    assert deferred == off == 0
    spread, spread_others, deferred, off = run(4)
    assert deferred >= 2 and off == deferred  # every deferred move went out when done
    assert spread_others == others
    assert set(spread) == set(at_once)
    for k, grid in at_once.items():
        assert spread[k].origin_xy == grid.origin_xy, k
        np.testing.assert_array_equal(spread[k].occupancy, grid.occupancy)


def test_loop_audit_measures_each_accepted_loop_against_the_truth(laps_run):
    # `vmnav loops`: one row per loop factor of the final graph, its error the one slam_report
    # takes the worst of, and each loop matched again on true poses
    from vmnav.shared.loop_audit import audit

    path = laps_run[0]
    graph, _ = graph_feed.last(iter_envelopes(path))
    loops = [tuple(f.keys) for f in graph.factors if f.kind == "loop"]
    result = audit(path)
    assert [(r.old_key, r.new_key) for r in result.rows] == loops
    assert max(r.error_m for r in result.rows) == pytest.approx(
        slam_report(path).worst_loop_error_m)
    for r in result.rows:
        assert r.dims in (1, 2) and r.error_z >= 0 and r.range_m > 0
        # on true poses the points bring a loop no farther from the truth than a metre here
        assert r.floor_error_m < 1.0 and abs(r.prior_heading_error_deg) < 10
    # the heading prior it reports is SLAM's own dead reckoning, replayed on the recorded DVL
    # and IMU: it reproduces the heading of every odometry factor
    from vmnav.shared import analysis, loop_audit

    stamps = dict(zip(graph.keys, graph.stamps_ns, strict=True))
    dr = loop_audit.dead_reckoned_headings(analysis.load_run(path),
                                            analysis.recorded_config(path),
                                            np.array(graph.stamps_ns))
    odometry = [f for f in graph.factors if f.kind == "odometry"]
    assert len(odometry) == len(graph.keys) - 1
    for f in odometry:
        j, i = f.keys
        assert math.remainder(dr[stamps[i]] - dr[stamps[j]] - f.measurement[2],
                              math.tau) == pytest.approx(0.0, abs=1e-9)
    proc = run_cli("loops", str(path), "--json", check=True)
    data = json.loads(proc.stdout)
    assert data["summary"]["loops"] == len(loops) == len(data["loops"])
    assert data["summary"]["over_1m"] == sum(r.error_m > 1.0 for r in result.rows)
    table = run_cli("loops", str(path), "--top", "2", check=True).stdout
    assert f"{len(loops)} loops" in table and "on true poses" in table


def test_a_slam_rerun_is_audited_and_drawn_with_the_truth_of_its_source(laps_run, tmp_path):
    # `vmnav rerun ... slam` records SLAM's output only: the audit, the SLAM report and the
    # plot read the truth and the sensors from the source it names, and (the same SLAM) find
    # the source's own loops and figures
    import shutil

    from vmnav.shared.loop_audit import audit

    source = tmp_path / "laps.mcap"
    shutil.copy(laps_run[0], source)
    rerun = tmp_path / "rerun.mcap"
    proc = run_cli("rerun", str(source), "slam", "--out", str(rerun), "--json")
    assert proc.returncode == 0, proc.stderr
    assert audit(rerun).rows == audit(laps_run[0]).rows
    assert slam_report(rerun) == slam_report(laps_run[0])  # the SLAM figures too
    # ... which the rerun prints beside the recorded run's
    quality = json.loads(proc.stdout)["slam"]
    assert quality["recorded"] == quality["rerun"] == slam_report(laps_run[0]).to_json()
    assert quality["rerun"]["loops_accepted"] >= 3
    proc = run_cli("plot", str(rerun), "--out", str(tmp_path / "rerun.png"))
    assert proc.returncode == 0 and (tmp_path / "rerun.png").stat().st_size > 0, proc.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.move(rerun, elsewhere / "rerun.mcap")
    source.rename(tmp_path / "gone.mcap")
    for command in ("loops", "plot"):
        proc = run_cli(command, str(elsewhere / "rerun.mcap"))
        assert proc.returncode != 0 and "Traceback" not in proc.stderr
        assert "sim/truth" in proc.stderr and "laps.mcap" in proc.stderr, command
    (tmp_path / "gone.mcap").rename(elsewhere / "laps.mcap")  # beside it: found there
    assert audit(elsewhere / "rerun.mcap").rows == audit(laps_run[0]).rows


def test_loop_audit_of_a_run_without_slam_is_a_clear_error(tmp_path):
    from .conftest import toy_run

    path = tmp_path / "toy.mcap"
    toy_run("inproc", path)
    proc = run_cli("loops", str(path))
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "no slam/graph" in proc.stderr


def test_loops_why_reruns_slam_and_says_how_every_candidate_ended(laps_run):
    # the re-run is the recorded SLAM: every loop of the recording was verified in it, and
    # no candidate is left without an outcome but those of the last keyframe
    from vmnav.shared.loop_audit import stretches, verifications

    path = laps_run[0]
    graph, _ = graph_feed.last(iter_envelopes(path))
    rows = verifications(path)
    ended = {(r.new_key, r.old_key): r.outcome for r in rows}
    loops = [tuple(f.keys) for f in graph.factors if f.kind == "loop"]
    assert loops and all(ended[(i, j)] == "verified" for j, i in loops)
    assert "queued" not in ended.values()
    assert all(r.new_key >= max(graph.keys) for r in rows if r.outcome == "run ended")
    assert sum(sum(c.values()) for *_, c in stretches(rows)) == len(rows)
    data = json.loads(run_cli("loops", str(path), "--why", "--json", check=True).stdout)
    assert sum(data["verifications"]["outcomes"].values()) == len(rows)
    assert data["verifications"]["outcomes"].get("verified", 0) >= len(loops)


def test_loops_why_says_how_the_candidates_ended_when_none_was_accepted(tmp_path):
    # what --why is for: a run whose revisits closed no loop. Here no candidate can pass the
    # fitness test (every source point within reach of the target), so none is accepted
    path = tmp_path / "none.mcap"
    cfg = load_config(run={"max_sim_time_s": 400.0}, mission={"world": LAPS},
                      control={"pose_source": "slam/pose"}, slam={"loop_min_fitness": 1.0})
    launch("explore", graph("explore"), cfg, "inproc", path)
    graph_, _ = graph_feed.last(iter_envelopes(path))
    assert not [f for f in graph_.factors if f.kind == "loop"]
    out = run_cli("loops", str(path), "--why", check=True, timeout=300).stdout
    assert "no accepted loop closure to audit" in out
    assert "loop candidates verified:" in out and "fitness" in out and "keyframes" in out


def test_loop_audit_of_a_mission_audits_its_own_loops_against_the_priors_truth(laps_run,
                                                                              tmp_path):
    # a mission on the laps exploration: its graph holds the prior's keyframes (on the
    # exploration's clock) and its own; the audit leaves the prior's own loops to the
    # exploration's audit and takes the prior's keyframes' truth from the prior's recording
    from vmnav.shared.loop_audit import audit

    prior = tmp_path / "prior.mcap"
    prior.write_bytes(laps_run[0].read_bytes())
    path = tmp_path / "mission.mcap"
    cfg = load_config(run={"max_sim_time_s": 120.0},
                      mission={"world": LAPS, "route": "planner", "goal": 1,
                               "prior": str(prior)})
    launch("mission", graph("mission"), cfg, "inproc", path)
    explored, _ = graph_feed.last(iter_envelopes(laps_run[0]))
    graph_, _ = graph_feed.last(iter_envelopes(path))
    first_own = len(explored.keys)
    prior_loops = [f for f in graph_.factors if f.kind == "loop" and f.keys[1] < first_own]
    own_loops = [tuple(f.keys) for f in graph_.factors
                 if f.kind == "loop" and f.keys[1] >= first_own]
    assert len(prior_loops) == sum(f.kind == "loop" for f in explored.factors) > 0
    assert own_loops, "the mission drives the exploration's first leg again: it closes loops"
    result = audit(path)
    assert (result.prior_loops, result.unaudited) == (len(prior_loops), 0)
    assert [(r.old_key, r.new_key) for r in result.rows] == own_loops
    for r in result.rows:  # against the right truth, a loop to the prior is right
        assert r.error_m < 1.0 and abs(r.heading_error_deg) < 3 and r.floor_error_m < 1.0
    # every keyframe that closed a loop to the prior passed near one in its heading
    v = result.views
    assert v is not None and v.keyframes == len(graph_.keys) - first_own
    to_prior_keys = {i for j, i in own_loops if j < first_own}
    assert len(to_prior_keys) <= v.in_heading <= v.near <= v.keyframes
    prior.unlink()  # without the prior's recording, the loops to its keyframes are left out
    result = audit(path)
    to_prior = sum(j < first_own for j, _ in own_loops)
    assert result.unaudited == to_prior and len(result.rows) == len(own_loops) - to_prior
    table = run_cli("loops", str(path), check=True).stdout
    assert "not audited here" in table and "left out" in table
    assert f"of its {v.keyframes} keyframes, {v.near} passed within" in table


def test_the_truth_fixed_slam_leaves_a_prior_on_the_truth(runs, tmp_path):
    """services/slam/oracle.py: the real SLAM with a true-pose fix per keyframe, swapped in by
    config; its graph sits on the truth where the real SLAM's does not."""
    path = tmp_path / "fixed.mcap"
    cfg = load_config(run={"max_sim_time_s": 45.0}, mission={"world": POOL},
                      control={"pose_source": "slam/pose"},
                      services={"slam": "vmnav.services.slam.oracle:make"})
    launch("explore", graph("explore"), cfg, "inproc", path)
    fixed, real = slam_report(path), slam_report(runs / "inproc.mcap")  # real: 90 s of it
    assert fixed.keyframes > 10
    assert fixed.graph_rmse_m < 0.1 < real.graph_rmse_m
    final = load_prior(path).graph
    fixes = [f for f in final.factors if f.kind == "prior"]
    assert sorted(k for f in fixes for k in f.keys) == sorted([0, *final.keys])  # start + one each
    sigma = np.sqrt(np.reshape(fixes[-1].covariance, (3, 3)).diagonal())
    assert sigma == pytest.approx(cfg.slam.prior_sigmas)
    ctx = RunContext("t", cfg, ("slam",), None, {})
    assert topics.SIM_TRUTH in build("slam", ctx).inputs
