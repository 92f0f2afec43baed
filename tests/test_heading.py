"""`vm-heading`: a virtual map per heading sector, and the utility that reads the sector a path
crosses each cell in (services/planner/heading.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vmnav.services.mapper.builder import build
from vmnav.services.planner.heading import HeadingCostMap, HeadingParams
from vmnav.services.planner.strategies import Beliefs, choose, make_strategy
from vmnav.services.planner.utility import (
    CostMap,
    samples_of,
    samples_with_headings,
)

from .test_mapper import COV, PRIOR_LOGDET, P, _graph, _occupancy

PARAMS = HeadingParams(alpha_per_m=3.0, step_m=0.5, sector_rad=math.radians(15),
                       gate_rad=math.radians(30), vmap=P)


def test_samples_carry_the_heading_of_their_segment():
    paths = [np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0]]),
             np.array([[5.0, 5.0]]),
             np.array([[0.0, 0.0], [-3.0, -3.0]])]
    x, y, pid, total, h = samples_with_headings(paths, 0.5)
    pts, pid2, total2 = samples_of(paths, 0.5)
    assert np.array_equal(np.column_stack([x, y]), pts) and np.array_equal(pid, pid2)
    assert np.array_equal(total, total2)
    first = pid == 0
    # along the first leg east, up the second leg north; the repeated vertex keeps east
    east = first & (y == 0.0) & (x < 10.0)
    north = first & (x == 10.0) & (y > 0.0)
    assert east.any() and north.any()
    assert np.allclose(h[east], 0.0) and np.allclose(h[north], math.pi / 2)
    assert np.allclose(h[pid == 2], -3 * math.pi / 4)
    assert np.allclose(h[pid == 1], 0.0)  # a point has no heading: 0


def _wall_graph(heading: float):
    """Keyframes along y = 20 m, all at `heading`, seeing a wall at y = 45 m."""
    poses = [(float(x), 20.0, heading) for x in range(10, 91, 4)]
    return _graph(poses, [COV] * len(poses)), _occupancy(walls=[(0, 45, 100, 47)])


def test_each_sector_is_the_map_of_the_keyframes_near_its_heading():
    graph, occ = _wall_graph(math.radians(80))  # heading about north, towards the wall
    hm = HeadingCostMap(graph, occ, PARAMS)
    assert hm.sectors == 24
    whole = np.asarray(build(graph, occ, P, 0).logdet).reshape(-1)
    for s in range(hm.sectors):
        centre = s * 15.0
        near = abs((80.0 - centre + 180.0) % 360.0 - 180.0) <= 30.0
        assert hm.keyframes[s] == (len(graph.poses) if near else 0)
        if near:
            assert np.allclose(hm.logdet[s], whole, rtol=0, atol=1e-9)
        else:
            assert np.allclose(hm.logdet[s], PRIOR_LOGDET)


def test_a_path_is_credited_only_in_the_heading_the_prior_saw_it_from():
    graph, occ = _wall_graph(0.0)  # driving east along the wall's side
    hm = HeadingCostMap(graph, occ, PARAMS)
    east = np.array([[20.0, 30.0], [80.0, 30.0]])
    west = east[::-1].copy()
    te, tw = hm.terms_of([east, west], 0.5)
    vm = CostMap(build(graph, occ, P, 0)).terms_of([east, west], 0.5)
    assert te.cells == tw.cells == vm[0].cells == vm[1].cells
    # east: what the paper's map says; west: nothing seen that way, the prior in every cell
    assert te.uncertainty == pytest.approx(vm[0].uncertainty, abs=1e-9)
    assert tw.uncertainty == pytest.approx(tw.cells * PRIOR_LOGDET)
    assert te.uncertainty < tw.uncertainty - 10.0


def test_the_strategy_builds_once_and_prefers_the_heading_that_can_close_a_loop():
    graph, occ = _wall_graph(0.0)
    strategy = make_strategy("vm-heading", 3.0, 0.5, heading=PARAMS)
    assert strategy.name == "vm-heading" and strategy.requires == ("slam/graph",)
    # the same route both ways: east along the prior's keyframes, and back west
    a = np.array([[20.0, 10.0], [20.0, 30.0], [80.0, 30.0], [80.0, 10.0]])
    scored = strategy.score([a[::-1].copy(), a], Beliefs(graph=graph, occupancy=occ))
    assert scored[0].terms.length_m == pytest.approx(scored[1].terms.length_m)
    assert scored[0].terms.cells == scored[1].terms.cells
    assert choose(scored) == 1
    built = strategy.costmap
    strategy.score([a], Beliefs(graph=_wall_graph(math.pi)[0], occupancy=occ))
    assert strategy.costmap is built  # built once, from the first graph it was given


def test_vm_heading_without_its_parameters_is_a_config_error():
    from vmnav.shared.errors import ConfigError

    with pytest.raises(ConfigError, match="HeadingParams"):
        make_strategy("vm-heading", 3.0, 0.5)


def test_vm_heading_rel_counts_each_cell_above_the_best_of_every_sector():
    graph, occ = _wall_graph(0.0)
    strategy = make_strategy("vm-heading-rel", 3.0, 0.5, heading=PARAMS)
    assert strategy.name == "vm-heading-rel" and strategy.requires == ("slam/graph",)
    a = np.array([[20.0, 10.0], [20.0, 30.0], [80.0, 30.0], [80.0, 10.0]])
    paths = [a, a[::-1].copy()]
    b = Beliefs(graph=graph, occupancy=occ)
    paper = make_strategy("vm-heading", 3.0, 0.5, heading=PARAMS).score(paths, b)
    rel = strategy.score(paths, b)
    lmin = strategy.costmap.logdet_min
    assert lmin == pytest.approx(strategy.costmap.logdet.min()) and lmin < PRIOR_LOGDET - 5
    for p, r in zip(paper, rel, strict=True):
        # exactly vm-heading's utility plus L_min for each crossed cell, never a negative cost
        assert r.terms.cells == p.terms.cells and r.terms.length_m == p.terms.length_m
        assert r.utility == pytest.approx(p.utility + p.terms.cells * lmin, rel=1e-12)
        assert r.terms.uncertainty >= 0.0
    assert choose(rel) == 0  # still the heading the prior saw the wall from


def test_vm_heading_rel_takes_the_shorter_path_on_a_well_localised_prior():
    # keyframes along y = 20 m both ways, each known to 3 cm: every cell near them is dark in
    # both headings, the prior a perfect exploration leaves (issue 12, cause 5)
    sharp = np.diag([1e-3, 1e-3, 1e-5])
    east = [(float(x), 20.0, 0.0) for x in range(10, 91, 4)]
    west = [(x, y, math.pi) for x, y, _ in east]
    graph = _graph(east + west, [sharp] * (2 * len(east)))
    occ = _occupancy(walls=[(0, 45, 100, 47)])
    short = np.array([[20.0, 25.0], [80.0, 25.0]])
    longer = np.array([[20.0, 25.0], [20.0, 21.0], [50.0, 29.0], [80.0, 21.0], [80.0, 25.0]])
    b = Beliefs(graph=graph, occupancy=occ)
    rel = make_strategy("vm-heading-rel", 3.0, 0.5, heading=PARAMS).score([short, longer], b)
    paper = make_strategy("vm-heading", 3.0, 0.5, heading=PARAMS).score([short, longer], b)
    assert rel[1].terms.cells > rel[0].terms.cells
    # the paper's sum pays the longer path for its extra dark cells; relative, it never does
    assert choose(paper) == 1
    assert choose(rel) == 0


def test_the_planner_service_builds_both_heading_strategies_from_the_run_config():
    from vmnav.services.planner.service import make
    from vmnav.shared.config import load_config
    from vmnav.shared.wiring import RunContext

    from .test_mission import POOL

    for name in ("vm-heading", "vm-heading-rel"):
        cfg = load_config(mission={"world": POOL, "goal": 1},
                          planner={"strategy": name, "heading_sector_deg": 20.0},
                          slam={"loop_max_heading_deg": 25.0})
        planner = make("planner", RunContext("t", cfg, ("planner",)))
        strategy = planner.strategy
        assert strategy.name == name and strategy.relative == (name == "vm-heading-rel")
        assert strategy.params.sector_rad == pytest.approx(math.radians(20.0))
        assert strategy.params.gate_rad == pytest.approx(math.radians(25.0))
