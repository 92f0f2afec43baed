"""The utility search (services/planner/search.py): the roadmap path that maximises a relative
utility, offered as one more candidate by `vm-rel-search` and `vm-heading-rel-search`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse.csgraph import dijkstra

from vmnav.services.planner.heading import HeadingCostMap
from vmnav.services.planner.roadmap import ClearanceMap, Roadmap, build_prm, polyline_samples
from vmnav.services.planner.search import UtilitySearch
from vmnav.services.planner.strategies import Beliefs, make_strategy
from vmnav.services.planner.utility import CostMap
from vmnav.shared import topics
from vmnav.shared.config import PlannerConfig
from vmnav.shared.errors import ConfigError

from .test_heading import PARAMS, _wall_graph
from .test_planner import WALL, grid_with, planner_inbox, vmap_of


@pytest.fixture(scope="module")
def roadmap():
    c = ClearanceMap(grid_with([WALL]), 85, 3.0, (0, 0, 100, 60))
    xy, edges = build_prm(c, 300, 10, seed=3, edge_step_m=0.5)
    r = Roadmap(xy, edges, 0.5, 8)
    r.update(c)
    return r


def _directed_costs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A cost that depends on where a segment lies and which way it runs: north of y = 30 m
    costs 4 per metre, and running west costs 2 per metre more."""
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    mid = 0.5 * (a + b)
    return length * (4.0 * (mid[:, 1] > 30.0) + 2.0 * (d[:, 0] < 0))


def _cost_of(points: np.ndarray, alpha: float) -> float:
    a, b = points[:-1], points[1:]
    return float((alpha * np.hypot(*(b - a).T) + _directed_costs(a, b)).sum())


@pytest.mark.parametrize(("p", "q"), [((20.0, 20.0), (80.0, 20.0)),
                                      ((85.0, 50.0), (15.0, 10.0)),
                                      ((10.0, 55.0), (90.0, 5.0))])
def test_the_search_finds_the_cheapest_path_that_dijkstra_finds(roadmap, p, q):
    alpha = 3.0
    p, q = np.array(p), np.array(q)
    route = UtilitySearch().route(roadmap, "k", _directed_costs, alpha, p, q)
    assert route is not None
    assert route.points[0] == pytest.approx(p) and route.points[-1] == pytest.approx(q)
    assert roadmap.map.free(polyline_samples(route.points, 0.5)).all()
    # the same weights in scipy, every way in: from p's links, through the edges, to q's
    e = roadmap.edges[roadmap.valid]
    xy = roadmap.xy
    fwd = alpha * np.hypot(*(xy[e[:, 1]] - xy[e[:, 0]]).T) + _directed_costs(xy[e[:, 0]],
                                                                             xy[e[:, 1]])
    bwd = alpha * np.hypot(*(xy[e[:, 1]] - xy[e[:, 0]]).T) + _directed_costs(xy[e[:, 1]],
                                                                             xy[e[:, 0]])
    n = len(xy)
    m = sparse.csr_matrix((np.r_[fwd, bwd], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(n, n))
    src, dst = roadmap.links(p), roadmap.links(q)
    dist = dijkstra(m, directed=True, indices=list(src))
    expected = min(
        _cost_of(np.array([p, xy[s]]), alpha) + dist[i, t] + _cost_of(np.array([xy[t], q]), alpha)
        for i, s in enumerate(src) for t in dst)
    if roadmap.map.segment_free(p, q, 0.5):
        expected = min(expected, _cost_of(np.array([p, q]), alpha))
    assert _cost_of(route.points, alpha) == pytest.approx(expected, rel=1e-9)
    # the cost is one of direction: the way back is another path, of its own cost
    back = UtilitySearch().route(roadmap, "k", _directed_costs, alpha, q, p)
    assert back is not None


def test_with_no_segment_cost_the_search_is_the_shortest_path(roadmap):
    p, q = np.array([20.0, 20.0]), np.array([80.0, 20.0])
    zero = lambda a, b: np.zeros(len(a))  # noqa: E731
    route = UtilitySearch().route(roadmap, "k", zero, 3.0, p, q)
    shortest = roadmap.shortest(p, q)
    # the same milestones (shortest() then joins the start straight to the farthest it sees)
    assert route.length_m >= shortest.length_m - 1e-9
    assert route.length_m <= shortest.length_m * 1.05


def test_new_costs_are_computed_for_a_new_key_and_reused_for_the_same(roadmap):
    calls = []

    def costs(a, b):
        calls.append(len(a))
        return np.zeros(len(a))

    search = UtilitySearch()
    p, q = np.array([20.0, 20.0]), np.array([80.0, 20.0])
    search.route(roadmap, "map 1", costs, 3.0, p, q)
    edges_costed = sum(c for c in calls if c == len(roadmap.edges))
    assert edges_costed == 2 * len(roadmap.edges)  # each edge, each way
    before = len(calls)
    search.route(roadmap, "map 1", costs, 3.0, q, p)
    assert all(c < len(roadmap.edges) for c in calls[before:])  # only the links again
    search.route(roadmap, "map 2", costs, 3.0, q, p)
    assert sum(c for c in calls[before:] if c == len(roadmap.edges)) == 2 * len(roadmap.edges)


def test_padding_counts_the_water_outside_the_map_as_unobserved():
    logdet = np.full((10, 10), -6.0)
    logdet[0, 0] = 4.0  # the prior's value: an unobserved cell
    cm = CostMap(vmap_of(logdet))  # 20 m square, 2 m cells, at the origin
    padded = cm.padded((-10.0, -4.0, 50.0, 30.0))
    assert padded.shape == (17, 30) and tuple(padded.origin) == (-10.0, -4.0)
    grid = padded.logdet.reshape(padded.shape)
    assert np.array_equal(grid[2:12, 5:15], logdet)
    assert (grid[:2] == 4.0).all() and (grid[:, 15:] == 4.0).all()
    assert padded.logdet_min == cm.logdet_min == -6.0
    outside = np.array([[30.0, 5.0], [45.0, 5.0]])  # east of the map
    b = Beliefs(costmap=cm, bounds_m=(-10.0, -4.0, 50.0, 30.0))
    (rel,) = make_strategy("vm-rel", 3.0, 0.5).score([outside], b)
    (srch,) = make_strategy("vm-rel-search", 3.0, 0.5).score([outside], b)
    assert rel.terms.cells == 0 and rel.terms.uncertainty == 0.0
    assert srch.terms.cells == 8 and srch.terms.uncertainty == pytest.approx(8 * 10.0)


def _search_planner(strategy):
    cfg = PlannerConfig(roadmap_milestones=400, strategy=strategy)
    from vmnav.services.planner.core import Planner

    return Planner("planner", cfg, make_strategy(strategy, 3.0, 0.5), (0, 0, 100, 60), 0)


def _candidates(strategy, vmap):
    out = _search_planner(strategy).step(0, planner_inbox((90.0, 50.0), (10.0, 50.0),
                                                          grid_with([]), vmap))
    (cands,) = [e.decode() for e in out if e.topic == topics.CANDIDATES]
    return cands


def test_vm_rel_search_takes_the_observed_detour_that_no_revisit_offers():
    # unobserved water (the prior, log det 4) between a start and a goal 80 m apart, and a
    # band the prior saw well (-8) along the south and up both sides: the detour is 2x longer
    logdet = np.full((30, 50), 4.0)
    logdet[:8, :] = -8.0
    logdet[:, :10] = -8.0
    logdet[:, 40:] = -8.0
    vmap = vmap_of(logdet)
    rel = _candidates("vm-rel", vmap)
    srch = _candidates("vm-rel-search", vmap)
    assert srch.strategy == "vm-rel-search"
    # vm-rel's candidates are all there, scored the same (the map covers the bounds)
    n = len(rel.candidates)
    assert len(srch.candidates) == n + 1
    for a, b in zip(rel.candidates, srch.candidates[:n], strict=True):
        assert a.path == b.path and a.utility == b.utility and a.kind == b.kind
    found = srch.candidates[n]
    assert found.kind == "search" and srch.chosen == n
    path = np.array(found.path)
    assert path[:, 1].min() < 16.0  # down into the observed band
    assert found.utility > max(c.utility for c in rel.candidates)
    # Algorithm 1's candidates stay near the straight line, at most r_pr off it
    for c in rel.candidates:
        assert np.array(c.path)[:, 1].min() > 16.0
    # it follows its path for d_sd, then replans
    assert math.hypot(found.waypoint[0] - 10.0, found.waypoint[1] - 50.0) <= 25.0 + 1e-6


def test_on_a_map_of_one_value_the_search_is_the_straight_line():
    srch = _candidates("vm-rel-search", vmap_of(np.full((30, 50), -8.0)))
    found = [c for c in srch.candidates if c.kind == "search"]
    assert len(found) == 1 and len(found[0].path) == 2  # straight to the goal
    assert srch.candidates[srch.chosen].length_m == pytest.approx(80.0)


def test_the_heading_search_costs_an_edge_by_the_way_it_runs():
    graph, occ = _wall_graph(0.0)  # the prior drove east along the wall
    strategy = make_strategy("vm-heading-rel-search", 3.0, 0.5, heading=PARAMS)
    assert strategy.name == "vm-heading-rel-search" and strategy.searches
    b = Beliefs(graph=graph, occupancy=occ, bounds_m=(0.0, 0.0, 100.0, 60.0))
    key, costs = strategy.segment_costs(b)
    assert isinstance(key, HeadingCostMap)
    east = costs(np.array([[20.0, 30.0]]), np.array([[80.0, 30.0]]))
    west = costs(np.array([[80.0, 30.0]]), np.array([[20.0, 30.0]]))
    assert east[0] >= 0.0 and west[0] > east[0] + 10.0


def test_the_search_needs_relative_costs():
    from vmnav.services.planner.strategies import VirtualMapStrategy

    with pytest.raises(ConfigError, match="relative"):
        VirtualMapStrategy(3.0, 0.5, relative=False, search=True)
    from vmnav.services.planner.heading import HeadingVirtualMapStrategy

    with pytest.raises(ConfigError, match="relative"):
        HeadingVirtualMapStrategy(PARAMS, relative=False, search=True)
    assert not getattr(make_strategy("vm-rel", 3.0, 0.5), "searches", False)
    assert not getattr(make_strategy("sd", 3.0, 0.5), "searches", False)


def test_a_search_mission_reaches_its_goal_and_replays_exactly(pool_prior, tmp_path):
    """A whole mission of vm-heading-rel-search on the fixture world: every replan offers the
    search's path, the chosen one is the best utility, and `vmnav replan` makes the same
    decisions from the recording."""
    import json

    from vmnav.shared.recording import iter_envelopes
    from vmnav.shared.runs import launch
    from vmnav.shared.wiring import graph

    from .conftest import run_cli
    from .test_mission import mission_config

    path = tmp_path / "search.mcap"
    result = launch("mission", graph("mission"),
                    mission_config(pool_prior, 2, "vm-heading-rel-search"), "inproc", path)
    assert result.status is not None and result.status.state == "reached"
    replans = [e.decode() for e in iter_envelopes(path) if e.topic == topics.CANDIDATES]
    assert len(replans) >= 2
    for c in replans:
        assert c.strategy == "vm-heading-rel-search"
        assert [k.kind for k in c.candidates].count("search") == 1
        assert c.chosen == int(np.argmax([k.utility for k in c.candidates]))
    proc = run_cli("replan", str(path), "--out", str(tmp_path / "again.mcap"), "--json",
                   timeout=300, check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["identical"] and summary["same"] == summary["replans"] == len(replans)
