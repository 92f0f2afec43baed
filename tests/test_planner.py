"""The planner's parts on hand-made inputs: A*, the roadmap, Algorithm 1, the utility, the
strategies, and the planner's typed failures."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse.csgraph import dijkstra

from vmnav.services.planner import actions as act
from vmnav.services.planner.astar import Graph
from vmnav.services.planner.core import Current, Planner, occupied_points
from vmnav.services.planner.failures import (
    GoalOccupied,
    GoalOutsideMap,
    NoPathFound,
    StartOccupied,
    TooManyReplans,
)
from vmnav.services.planner.roadmap import (
    ClearanceMap,
    Roadmap,
    build_prm,
    edge_samples,
    polyline_samples,
    samples,
)
from vmnav.services.planner.strategies import Beliefs, choose, make_strategy
from vmnav.services.planner.utility import CostMap, samples_of, utility
from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import PlannerConfig
from vmnav.shared.errors import ConfigError, VmnavError
from vmnav.shared.messages import Goal, OccupancyGrid, PoseEstimate, VirtualMap

from .conftest import fresh_python


def random_graph(seed: int, n: int = 300, radius: float = 14.0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 100, size=(n, 2))
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    i, j = np.nonzero(np.triu(d < radius, 1))
    w = d[i, j] * rng.uniform(1.0, 1.5, len(i))  # weights at least the distance: A* admissible
    m = sparse.coo_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
    return xy, m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_astar_equals_scipy_shortest_paths(seed):
    xy, m = random_graph(seed)
    g = Graph(xy, m.indptr, m.indices, m.data)
    dist = dijkstra(m, directed=False)
    rng = np.random.default_rng(seed + 10)
    checked = 0
    for a, b in rng.integers(0, len(xy), size=(60, 2)):
        found = g.search({int(a): 0.0}, {int(b): 0.0}, tuple(xy[b]))
        if not np.isfinite(dist[a, b]):
            assert found is None
            continue
        nodes, cost = found
        assert cost == pytest.approx(dist[a, b], rel=1e-12)
        assert nodes[0] == a and nodes[-1] == b
        # the node sequence is a real path of that cost
        walked = sum(m[u, v] for u, v in zip(nodes[:-1], nodes[1:], strict=True))
        assert walked == pytest.approx(cost, rel=1e-12)
        checked += 1
    assert checked > 30


def test_astar_with_several_sources_and_targets():
    xy, m = random_graph(5)
    g = Graph(xy, m.indptr, m.indices, m.data)
    dist = dijkstra(m, directed=False)
    goal = np.array([50.0, 50.0])
    sources = {3: 2.0, 17: 0.5}
    near = np.argsort(np.hypot(*(xy - goal).T))[:4]
    targets = {int(t): float(np.hypot(*(xy[t] - goal))) for t in near}
    nodes, cost = g.search(sources, targets, tuple(goal))
    expected = min(c + dist[s, t] + targets[t] for s, c in sources.items() for t in targets)
    assert cost == pytest.approx(expected, rel=1e-12)


def grid_with(boxes, size=(100.0, 60.0), res=0.5):
    """An occupancy grid (percent) with fully occupied boxes (x0, y0, x1, y1), the rest free."""
    rows, cols = int(size[1] / res), int(size[0] / res)
    occ = np.zeros((rows, cols), np.int8)
    for x0, y0, x1, y1 in boxes:
        occ[int(y0 / res):int(y1 / res), int(x0 / res):int(x1 / res)] = 100
    return OccupancyGrid(0, (0.0, 0.0), res, occ)


WALL = (45.0, 0.0, 55.0, 45.0)  # a wall from the south edge with a 15 m gap in the north


def test_clearance_keeps_off_obstacles():
    c = ClearanceMap(grid_with([WALL]), 85, 3.0, (0, 0, 100, 60))
    assert not c.free(np.array([[50.0, 20.0]]))[0]
    assert not c.free(np.array([[43.0, 20.0]]))[0]  # within the clearance
    assert c.free(np.array([[40.0, 20.0]]))[0]
    assert c.free(np.array([[43.0, 20.0]]), clearance=False)[0]
    assert not c.free(np.array([[-1.0, 20.0]]))[0]  # outside the bounds
    assert c.free_point(40.0, 20.0) and not c.free_point(43.0, 20.0)


def test_the_bounds_keep_the_clearance_as_a_wall_does():
    # a world's edge may cut a structure that goes on past it (a breakwater run to the edge,
    # unmapped at its end): a path keeps the clearance from the bounds, only the vehicle's own
    # surroundings need not
    c = ClearanceMap(grid_with([]), 85, 3.0, (0, 0, 100, 60))
    edge = np.array([[50.0, 57.5], [98.0, 30.0], [50.0, 1.0], [1.5, 30.0]])
    assert not c.free(edge).any() and c.free(edge, clearance=False).all()
    assert not any(c.free_point(x, y) for x, y in edge.tolist())
    assert c.free(np.array([[50.0, 56.0], [96.0, 30.0]])).all()
    assert not c.widened(5.0).free(np.array([[50.0, 56.0]]))[0]
    # off the grid but inside the bounds: the same rule
    wider = ClearanceMap(grid_with([]), 85, 3.0, (-20, -20, 120, 80))
    off = np.array([[110.0, 30.0], [118.0, 30.0], [50.0, -18.0], [50.0, 70.0]])
    assert wider.free(off).tolist() == [True, False, False, True]
    assert [wider.free_point(x, y) for x, y in off.tolist()] == [True, False, False, True]
    # a wall run to the bound, its end 4 m short of the other: no way round it
    closed = ClearanceMap(grid_with([(45.0, 0.0, 55.0, 56.0)]), 85, 3.0, (0, 0, 100, 60))
    xy, edges = build_prm(closed, 400, 10, seed=7, edge_step_m=0.5)
    roadmap = Roadmap(xy, edges, 0.5, 8)
    roadmap.update(closed)
    assert roadmap.shortest(np.array([20.0, 20.0]), np.array([80.0, 20.0])) is None


def test_the_one_point_check_agrees_with_the_array_check_everywhere():
    # OMPL's validity checker (plain floats) and the roadmap's edge checks (numpy) must agree, or
    # a roadmap edge would be grown through a cell that its check then calls blocked
    c = ClearanceMap(grid_with([WALL]), 85, 3.0, (-10, -5, 110, 60)).widened(4.5)
    rng = np.random.default_rng(5)
    xy = np.vstack([rng.uniform(-15, 115, (20000, 2)),  # also outside the bounds and the grid
                    np.column_stack([np.arange(0, 100, 0.25), np.full(400, 20.0)])])  # cell edges
    assert [c.state_free(p) for p in xy.tolist()] == c.free(xy).tolist()


def test_an_updated_clearance_map_is_the_map_built_afresh():
    # the planner redoes the distance transform only near the cells whose obstacle state
    # changed: after every change (walls appear, move, vanish, one at the grid's edge, none at
    # all, nothing changed) the map is the fresh one cell for cell, at every clearance
    rng = np.random.default_rng(8)
    occ = np.where(rng.random((120, 200)) < 0.002, 100, 0).astype(np.int8)
    occ[:, 150:] = -1
    reach = 8.5

    def grid(cells):
        return OccupancyGrid(0, (-3.0, 2.0), 0.5, cells.copy())

    held = ClearanceMap(grid(occ), 85, 3.0, (-3, 2, 97, 62), reach)
    changes = [(10, 30, 40, 44, 100), (50, 52, 0, 200, 100), (10, 30, 40, 44, 0),
               (0, 3, 195, 200, 90), (60, 61, 120, 121, 50), (0, 120, 0, 200, 0),
               (70, 75, 20, 30, 100), (70, 75, 20, 30, 100)]
    for r0, r1, c0, c1, value in changes:
        occ[r0:r1, c0:c1] = value
        held = held.updated(grid(occ))
        fresh = ClearanceMap(grid(occ), 85, 3.0, (-3, 2, 97, 62), reach)
        if fresh.distance is None:
            assert held.distance is None
        else:
            np.testing.assert_array_equal(held.distance, fresh.distance)
        for clearance in (3.0, 5.25, 8.0):
            np.testing.assert_array_equal(held.widened(clearance).blocked,
                                          fresh.widened(clearance).blocked)
    # kept only up to reach: the same blocked cells as a map with every distance
    whole = ClearanceMap(grid(occ), 85, 3.0, (-3, 2, 97, 62))
    np.testing.assert_array_equal(whole.widened(8.0).blocked, held.widened(8.0).blocked)
    with pytest.raises(ValueError, match="beyond"):
        held.widened(8.3)


@pytest.fixture(scope="module")
def prm():
    c = ClearanceMap(grid_with([WALL]), 85, 3.0, (0, 0, 100, 60))
    xy, edges = build_prm(c, 400, 10, seed=7, edge_step_m=0.5)
    return c, xy, edges


def test_prm_is_seeded_and_its_edges_are_free(prm):
    c, xy, edges = prm
    assert len(xy) == 400 and len(edges) > 800
    again = build_prm(c, 400, 10, seed=7, edge_step_m=0.5)
    other = build_prm(c, 400, 10, seed=8, edge_step_m=0.5)
    assert np.array_equal(again[0], xy) and np.array_equal(again[1], edges)
    assert not np.array_equal(other[0][:20], xy[:20])
    assert c.free(xy).all()
    for a, b in edges[::7]:
        assert c.segment_free(xy[a], xy[b], 0.5)


def test_edge_samples_are_the_same_floats_as_one_segment_at_a_time(prm):
    _, xy, edges = prm
    rng = np.random.default_rng(3)
    a = np.vstack([xy[edges[:, 0]], rng.uniform(-50, 150, (500, 2)), [[3.0, 4.0]]])
    b = np.vstack([xy[edges[:, 1]], a[len(edges):-1] + rng.normal(0, 8, (500, 2)), [[3.0, 4.0]]])
    points, of = edge_samples(a, b, 0.5)
    parts = [samples(p, q, 0.5) for p, q in zip(a, b, strict=True)]
    assert points.tobytes() == np.vstack(parts).tobytes()  # bit for bit: the roadmap's digests
    assert np.array_equal(of, np.repeat(np.arange(len(parts)), [len(p) for p in parts]))
    assert edge_samples(np.zeros((0, 2)), np.zeros((0, 2)), 0.5)[0].shape == (0, 2)


def test_shortest_path_goes_around_the_wall_and_replans_when_blocked(prm):
    c, xy, edges = prm
    roadmap = Roadmap(xy, edges, 0.5, 8)
    roadmap.update(c)
    start, goal = np.array([20.0, 20.0]), np.array([80.0, 20.0])
    route = roadmap.shortest(start, goal)
    assert route is not None
    assert route.points[:, 1].max() > 45.0  # through the northern gap
    assert c.free(polyline_samples(route.points, 0.5)).all()
    assert route.length_m >= 2 * math.hypot(30, 25) - 1e-6  # no shorter than via the gap
    # an obstacle observed in the gap closes it: the edges through it drop out
    closed = ClearanceMap(grid_with([WALL, (45.0, 45.0, 55.0, 60.0)]), 85, 3.0, (0, 0, 100, 60))
    assert roadmap.update(closed) > 0
    assert roadmap.shortest(start, goal) is None


def test_a_route_is_joined_at_the_farthest_milestone_the_vehicle_reaches_straight():
    # the vehicle in a gap's mouth links only to its nearest milestone, behind it; the route
    # then comes back past the vehicle and through the gap: it is joined beyond instead
    walls = grid_with([(0.0, 28.0, 45.0, 32.0), (55.0, 28.0, 100.0, 32.0)])
    behind, beyond = (50.0, 15.0), (50.0, 40.0)
    roadmap = Roadmap(np.array([behind, beyond]), np.array([[0, 1]]), 0.5, 1)
    roadmap.update(ClearanceMap(walls, 85, 3.0, (0, 0, 100, 60)))
    here, goal = np.array([50.0, 22.0]), np.array([80.0, 50.0])
    route = roadmap.shortest(here, goal, p_clearance=False)
    assert route is not None
    np.testing.assert_allclose(route.points, [here, beyond, goal])
    assert route.length_m == pytest.approx(18.0 + math.hypot(30.0, 10.0))
    # the farthest it reaches: not the milestone beyond the gap, which a wall hides
    west, mouth = (35.0, 15.0), (50.0, 20.0)
    roadmap = Roadmap(np.array([west, mouth, beyond]), np.array([[0, 1], [1, 2]]), 0.5, 1)
    roadmap.update(ClearanceMap(walls, 85, 3.0, (0, 0, 100, 60)))
    here = np.array([30.0, 20.0])
    route = roadmap.shortest(here, goal, p_clearance=False)
    assert route is not None
    np.testing.assert_allclose(route.points, [here, mouth, beyond, goal])


def test_algorithm_1_picks_the_candidates_closest_to_the_path_with_separation():
    sd = np.array([[0.0, 0.0], [100.0, 0.0]])
    centres = np.array([[30.0, 20.0], [70.0, -40.0]])
    xy, heading = act.revisit_circles(centres, 15.0, 36)
    chosen = act.place_revisiting(xy, heading, sd, n_pr=3, d_pr_m=10.0)
    # the circle around (30, 20) reaches down to y = 5: its bottom points are the closest
    assert chosen[0].xy == pytest.approx((30.0, 5.0))
    assert chosen[0].heading_rad == pytest.approx(math.pi / 2)  # faces its cluster
    # its neighbours at 260..240 deg lie within d_pr of it; the next at 230 and 310 deg do not
    c, s = math.cos(math.radians(230)), math.sin(math.radians(230))
    expected = {(30.0, 5.0), (round(30 + 15 * c, 6), round(20 + 15 * s, 6)),
                (round(30 - 15 * c, 6), round(20 + 15 * s, 6))}
    assert {(round(a.xy[0], 6), round(a.xy[1], 6)) for a in chosen} == expected
    for a in chosen:
        for b in chosen:
            if a is not b:
                assert math.dist(a.xy, b.xy) >= 10.0
    # no more than there are
    assert len(act.place_revisiting(xy, heading, sd, n_pr=500, d_pr_m=10.0)) < len(xy)


def test_clusters_of_occupied_cells():
    occ = grid_with([(10, 10, 14, 14), (80, 40, 84, 44)])
    c = ClearanceMap(occ, 85, 3.0, (0, 0, 100, 60))
    pts = occupied_points(c, 2.0)
    centres = act.cluster_centres(pts, 2, seed=0)
    centres = centres[np.argsort(centres[:, 0])]
    assert centres == pytest.approx(np.array([[12.0, 12.0], [82.0, 42.0]]), abs=0.01)


def test_clustering_loads_without_pandas_and_leaves_it_importable():
    """A fresh interpreter: scikit-learn loads with pandas hidden, k-means runs, and pandas
    imports afterwards (a scikit-learn that needed pandas would fail here)."""
    code = ("import sys\n"
            "from vmnav.services.planner.actions import cluster_centres, import_clustering\n"
            "import_clustering()\n"
            "assert 'pandas' not in sys.modules, 'scikit-learn loaded pandas'\n"
            "import numpy as np\n"
            "c = cluster_centres(np.array([[0., 0.], [0., 1.], [9., 9.], [9., 8.]]), 2, 0)\n"
            "print(sorted(round(float(v), 3) for v in c[:, 1]))\n"
            "import pandas\n"
            "print(pandas.DataFrame({'a': [1]}).shape)\n")
    assert fresh_python(code).split("\n")[:2] == ["[0.5, 8.5]", "(1, 1)"]


def test_the_utility_kernel_is_compiled_before_the_first_replan_times_the_utility():
    """A fresh interpreter: when the first replan times its candidates' utility, the compiled
    kernel is already there, so a fresh install's first replan does not count seconds of
    compiling as utility evaluation (nor does start-up: it compiles with the first roadmap)."""
    code = ("from tests.test_planner import WALL, grid_with, planner_inbox, small_planner\n"
            "from vmnav.services.planner import utility\n"
            "p = small_planner('sd')\n"
            "assert not utility._terms_kernel.signatures\n"
            "seen = []\n"
            "class Watched:\n"
            "    def __init__(self, inner):\n"
            "        self.inner, self.name = inner, inner.name\n"
            "        self.requires, self.uses_revisits = inner.requires, inner.uses_revisits\n"
            "    def score(self, paths, beliefs):\n"
            "        seen.append(len(utility._terms_kernel.signatures))\n"
            "        return self.inner.score(paths, beliefs)\n"
            "p.strategy = Watched(p.strategy)\n"
            "p.step(0, planner_inbox((80.0, 20.0), (20.0, 20.0), grid_with([WALL])))\n"
            "print(seen)\n")
    assert fresh_python(code).strip() == "[1]"


def test_a_strategy_compiles_its_kernels_before_the_first_replan_scores():
    calls = []

    class Compiling:  # a strategy with kernels of its own, as em has
        def __init__(self, inner):
            self.inner, self.name = inner, inner.name
            self.requires, self.uses_revisits = inner.requires, inner.uses_revisits

        def compile_kernels(self):
            calls.append("compile")

        def score(self, paths, beliefs):
            calls.append("score")
            return self.inner.score(paths, beliefs)

    p = small_planner("sd")
    p.strategy = Compiling(p.strategy)
    p.step(0, planner_inbox((80.0, 20.0), (20.0, 20.0), grid_with([WALL])))
    assert calls == ["compile", "score"]


def test_shortest_distance_actions_along_the_path():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 40.0]])
    (a,) = act.shortest_distance_actions(path, 25.0, 1)
    assert a.xy == pytest.approx((10.0, 15.0)) and a.heading_rad == pytest.approx(math.pi / 2)
    near = act.shortest_distance_actions(np.array([[0.0, 0.0], [5.0, 0.0]]), 25.0, 1)
    assert near[0].xy == (5.0, 0.0)  # the goal when it is nearer than d_sd
    assert len(act.shortest_distance_actions(path, 10.0, 3)) == 3


def vmap_of(logdet: np.ndarray, res: float = 2.0) -> VirtualMap:
    s = np.exp(logdet / 2.0)  # cov = s I: log det = 2 log s
    return VirtualMap(0, (0.0, 0.0), res, s, np.zeros_like(s), s.copy())


def test_utility_equals_the_sum_by_hand():
    rng = np.random.default_rng(3)
    logdet = rng.uniform(-3, 4, size=(10, 20))
    cm = CostMap(vmap_of(logdet))
    # along row 2 (y in [4, 6)) from x = 1 to x = 15: columns 0..7
    path = np.array([[1.0, 5.0], [15.0, 5.0]])
    t = cm.terms(path, 0.5)
    assert t.cells == 8
    assert t.uncertainty == pytest.approx(logdet[2, 0:8].sum(), rel=1e-9)
    assert t.length_m == pytest.approx(14.0)
    assert utility(t, 3.0) == pytest.approx(-logdet[2, 0:8].sum() - 42.0)
    # an L: up column 7 from row 2 to row 6; the corner cell counts once
    path = np.array([[1.0, 5.0], [15.0, 5.0], [15.0, 13.0]])
    t = cm.terms(path, 0.5)
    expected = logdet[2, 0:8].sum() + logdet[3:7, 7].sum()
    assert t.uncertainty == pytest.approx(expected, rel=1e-9) and t.cells == 12


def test_all_candidates_in_one_pass_cross_the_cells_of_each_alone():
    rng = np.random.default_rng(4)
    logdet = rng.uniform(-3, 4, size=(40, 60))
    cm = CostMap(vmap_of(logdet))
    paths = [np.cumsum(rng.uniform(-8, 12, size=(rng.integers(2, 12), 2)), axis=0) + 20
             for _ in range(6)]
    paths += [np.array([[5.0, 5.0]]), np.array([[5.0, 5.0], [5.0, 5.0], [9.0, 9.0]])]
    pts, pid, lengths = samples_of(paths, 0.5)
    for k, p in enumerate(paths):
        alone = polyline_samples(p, 0.5)
        # the same points: every sample of the polyline, and its vertices
        got = pts[pid == k]
        assert np.abs(got[:, None] - alone[None]).sum(-1).min(0).max() < 1e-9
        assert np.abs(alone[:, None] - got[None]).sum(-1).min(0).max() < 1e-9
        ij = np.floor(alone / 2.0).astype(int)
        ij = ij[(ij[:, 0] >= 0) & (ij[:, 0] < 60) & (ij[:, 1] >= 0) & (ij[:, 1] < 40)]
        cells = np.unique(ij[:, 1] * 60 + ij[:, 0])
        t = cm.terms_of(paths, 0.5)[k]
        assert t.cells == len(cells) and lengths[k] == pytest.approx(t.length_m)
        assert t.length_m == pytest.approx(float(np.hypot(*np.diff(p, axis=0).T).sum()))
        assert t.uncertainty == pytest.approx(logdet.reshape(-1)[cells].sum(), rel=1e-12)


def test_vm_rel_counts_each_cell_above_the_best_one():
    rng = np.random.default_rng(5)
    logdet = rng.uniform(-3, 4, size=(30, 30))
    cm = CostMap(vmap_of(logdet))
    paths = [np.array([[3.0, 3.0], [50.0, 8.0]]), np.array([[3.0, 3.0], [20, 50], [50, 8]])]
    b = Beliefs(costmap=cm)
    vm = make_strategy("vm", 3.0, 0.5).score(paths, b)
    rel = make_strategy("vm-rel", 3.0, 0.5).score(paths, b)
    assert make_strategy("vm-rel", 3.0, 0.5).name == "vm-rel"
    for a, r in zip(vm, rel, strict=True):
        # exactly the paper's utility plus L_min for each crossed cell
        assert r.terms.cells == a.terms.cells and r.terms.length_m == a.terms.length_m
        assert r.utility == pytest.approx(a.utility + a.terms.cells * logdet.min(), rel=1e-12)
        assert r.terms.uncertainty >= 0.0


def test_vm_rel_takes_the_shortest_path_on_a_uniformly_well_localised_map():
    cm = CostMap(vmap_of(np.full((40, 60), -8.0)))  # sigma about 0.14 m everywhere
    short = np.array([[10.0, 10.0], [100.0, 10.0]])
    longer = np.array([[10.0, 10.0], [10.0, 70.0], [100.0, 70.0], [100.0, 10.0]])
    b = Beliefs(costmap=cm)
    # the paper's sum pays +8 per crossed cell, 4 per metre along the grid: more than alpha
    assert choose(make_strategy("vm", 3.0, 0.5).score([short, longer], b)) == 1
    assert choose(make_strategy("vm-rel", 3.0, 0.5).score([short, longer], b)) == 0


def test_strategies_choose_by_their_utility():
    logdet = np.full((30, 30), 4.0)
    logdet[:, 20:] = -4.0  # well-localised water in the east
    cm = CostMap(vmap_of(logdet))
    short = np.array([[10.0, 2.0], [10.0, 58.0]])
    detour = np.array([[10.0, 2.0], [45.0, 2.0], [45.0, 58.0], [10.0, 58.0]])
    vm = make_strategy("vm", 3.0, 0.5)
    sd = make_strategy("sd", 3.0, 0.5)
    b = Beliefs(costmap=cm)
    assert choose(sd.score([short, detour], b)) == 0
    # 56 m through 28 cells of log det 4 vs 126 m with ~46 cells at -4: VM takes the detour
    # only when alpha is small enough
    assert choose(make_strategy("vm", 0.5, 0.5).score([short, detour], b)) == 1
    assert choose(vm.score([short, detour], b)) == 0
    with pytest.raises(ConfigError, match="unknown planner strategy"):
        make_strategy("nope", 3.0, 0.5)


def planner_inbox(goal_xy, pose_xy, occupancy, vmap=None, tol=2.0):
    inbox = [Envelope.wrap(topics.GOAL, 0, Goal(x_m=goal_xy[0], y_m=goal_xy[1], tolerance_m=tol)),
             Envelope.wrap(topics.SLAM_POSE, 0, PoseEstimate(
                 x_m=pose_xy[0], y_m=pose_xy[1], yaw_rad=0.0,
                 covariance=tuple(np.eye(3).reshape(-1) * 0.01))),
             Envelope.wrap(topics.SLAM_OCCUPANCY, 0, occupancy)]
    if vmap is not None:
        inbox.append(Envelope.wrap(topics.VIRTUAL_MAP, 0, vmap))
    return inbox


def small_planner(strategy="vm"):
    cfg = PlannerConfig(roadmap_milestones=300, strategy=strategy)
    return Planner("planner", cfg, make_strategy(strategy, 3.0, 0.5), (0, 0, 100, 60), 0)


@pytest.mark.parametrize(("goal", "pose", "failure"), [
    ((50.0, 20.0), (20.0, 20.0), GoalOccupied),
    ((150.0, 20.0), (20.0, 20.0), GoalOutsideMap),
    ((80.0, 20.0), (50.0, 20.0), StartOccupied),
])
def test_planner_fails_with_a_typed_failure(goal, pose, failure):
    p = small_planner("sd")
    out = p.step(100_000_000, planner_inbox(goal, pose, grid_with([WALL])))
    paths = [e.decode() for e in out if e.topic == topics.PATH]
    assert len(paths) == 1 and paths[0].kind == "none" and paths[0].failure == failure.code
    assert paths[0].reason  # and says why in words
    assert p.step(200_000_000, []) == []  # and it stays quiet


def test_planner_fails_when_no_path_exists():
    closed = grid_with([WALL, (45.0, 45.0, 55.0, 60.0)])
    p = small_planner("sd")
    inbox = planner_inbox((80.0, 20.0), (20.0, 20.0), closed)
    (path,) = [e.decode() for e in p.step(0, inbox) if e.topic == topics.PATH]
    assert path.kind == "none" and path.failure == NoPathFound.code
    assert isinstance(NoPathFound("x"), VmnavError)  # the CLI prints it as one line


def test_a_goal_within_the_clearance_of_a_wall_is_approached_not_refused():
    # drift can map a wall a few metres from where it is, and so within the clearance of a
    # goal that lies 10 m from it: here the goal is 1.5 m off the wall's face (3 m clearance)
    goal = np.array([43.5, 20.0])
    p = small_planner("sd")
    (path,) = [e.decode() for e in p.step(0, planner_inbox(goal, (25.0, 22.0), grid_with([WALL])))
               if e.topic == topics.PATH]
    assert path.kind == "sd" and path.final and p.current.goal_within_clearance
    assert np.allclose(path.path[-1], goal)
    # ... by a path that keeps the clearance except near its two ends, and misses the wall there
    pts = polyline_samples(np.array(path.path), 0.25)
    c = p.base
    ends = c.near_end(pts, pts[0]) | c.near_end(pts, goal)
    assert c.free(pts[~ends]).all() and c.free(pts[ends], clearance=False).all()
    assert not c.free(goal[None])[0]  # the goal is within the clearance
    # the same map again is no reason to replan (near the goal only obstacles count) ...
    assert p.step(1, [Envelope.wrap(topics.SLAM_OCCUPANCY, 1, grid_with([WALL]))]) == []
    # ... a wall laid across the approach is
    across = grid_with([WALL, (34.0, 20.0, 35.0, 22.5)])
    out = [e.decode() for e in p.step(2, [Envelope.wrap(topics.SLAM_OCCUPANCY, 2, across)])
           if e.topic == topics.PATH]
    assert out and out[0].trigger == "blocked"
    # a goal inside the wall is still refused, and one with room for the clearance is planned
    # as it always was
    q = small_planner("sd")
    q.step(0, planner_inbox((40.0, 20.0), (25.0, 22.0), grid_with([WALL])))
    assert q.current is not None and not q.current.goal_within_clearance


def _pose(t_ns, xy):
    return [Envelope.wrap(topics.SLAM_POSE, t_ns, PoseEstimate(
        x_m=xy[0], y_m=xy[1], yaw_rad=0.0, covariance=tuple(np.eye(3).reshape(-1) * 0.01)))]


def _paths(out):
    return [e.decode() for e in out if e.topic == topics.PATH]


def test_a_waypoint_the_path_starts_beside_is_reached_on_the_way_back():
    # a path out of a corner may double back past its own waypoint (seen in a narrow gap: 25 m
    # along, the waypoint lay 2.5 m from the vehicle, and it replanned at every tick until
    # planner.max_replans): it counts as reached only once the vehicle has been farther away
    p = small_planner("sd")
    _paths(p.step(0, planner_inbox((80.0, 20.0), (20.0, 20.0), grid_with([WALL]))))
    first = p.replans
    out_and_back = np.array([[20.0, 20.0], [30.0, 20.0], [30.0, 22.0], [21.0, 22.0]])
    p.current = Current(np.array([21.0, 22.0]), out_and_back, final=False, left=False)
    for k, xy in enumerate([(20.0, 20.0), (22.0, 20.0), (25.0, 20.0), (30.0, 21.0)]):
        assert _paths(p.step((k + 1) * 100_000_000, _pose(0, xy))) == []
    (path,) = _paths(p.step(500_000_000, _pose(0, (22.0, 22.0))))
    assert path.trigger == "waypoint" and p.replans == first + 1


def test_a_waypoint_within_the_tolerance_all_along_is_reached_at_once():
    # ... and a path that never leaves the tolerance (an action nearer than it) is not waited on
    cfg = PlannerConfig(roadmap_milestones=300, strategy="sd", d_sd_m=2.0)
    p = Planner("planner", cfg, make_strategy("sd", 3.0, 0.5), (0, 0, 100, 60), 0)
    (first,) = _paths(p.step(0, planner_inbox((80.0, 20.0), (20.0, 20.0), grid_with([WALL]))))
    assert not first.final and p.current.left
    (path,) = _paths(p.step(100_000_000, _pose(0, (20.5, 20.0))))
    assert path.trigger == "waypoint"


def test_planner_fails_after_too_many_replans():
    p = Planner("planner", PlannerConfig(roadmap_milestones=300, strategy="sd", max_replans=1),
                make_strategy("sd", 3.0, 0.5), (0, 0, 100, 60), 0)
    inbox = planner_inbox((80.0, 20.0), (20.0, 20.0), grid_with([WALL]))
    first = [e.decode() for e in p.step(0, inbox) if e.topic == topics.PATH]
    assert first[0].kind == "sd"
    near = first[0].waypoint  # at the waypoint: the second replan is one too many
    out = p.step(1, [Envelope.wrap(topics.SLAM_POSE, 1, PoseEstimate(
        x_m=near[0], y_m=near[1], yaw_rad=0.0, covariance=tuple(np.eye(3).reshape(-1))))])
    (path,) = [e.decode() for e in out if e.topic == topics.PATH]
    assert path.failure == TooManyReplans.code


def test_planner_publishes_candidates_path_and_timing():
    logdet = np.full((30, 50), 4.0)
    out = small_planner("vm").step(0, planner_inbox(
        (80.0, 20.0), (20.0, 20.0), grid_with([WALL]), vmap_of(logdet)))
    by = {}
    for e in out:
        by.setdefault(e.topic, []).append(e.decode())
    (cands,) = by[topics.CANDIDATES]
    (path,) = by[topics.PATH]
    assert cands.candidates[0].kind == "sd" and path.trigger == "start"
    assert {c.kind for c in cands.candidates} == {"sd", "pr"}
    chosen = cands.candidates[cands.chosen]
    assert chosen.utility == max(c.utility for c in cands.candidates)
    assert tuple(path.waypoint) == tuple(chosen.waypoint)
    for c in cands.candidates:  # every candidate runs from the vehicle to the goal
        assert c.path[0] == pytest.approx((20.0, 20.0)) and c.path[-1] == pytest.approx((80, 20))
    names = {t.name for t in by[topics.timing("planner")]}
    assert {"roadmap", "utility", "astar", "replan"} <= names


def _planned_path(sigma_m: float, occupancy, goal, pose):
    p = small_planner("sd")
    inbox = planner_inbox(goal, pose, occupancy)
    inbox[1] = Envelope.wrap(topics.SLAM_POSE, 0, PoseEstimate(
        x_m=pose[0], y_m=pose[1], yaw_rad=0.0,
        covariance=tuple(np.diag([sigma_m ** 2, (sigma_m / 2) ** 2, 1e-4]).reshape(-1))))
    out = p.step(0, inbox)
    (path,) = [e.decode() for e in out if e.topic == topics.PATH]
    (cands,) = [e.decode() for e in out if e.topic == topics.CANDIDATES]
    return p, path, cands.candidates[cands.chosen].path  # the whole way to the goal


def test_the_clearance_grows_with_the_position_uncertainty():
    # a wall with a 14 m passage along the south bound (short) and a 24 m one along the north
    # bound (long); the bounds keep the clearance as the wall does
    occupancy = grid_with([(45.0, 14.0, 55.0, 36.0)])
    sure, _, sure_path = _planned_path(0.05, occupancy, (80.0, 10.0), (20.0, 10.0))
    lost, _, lost_path = _planned_path(3.0, occupancy, (80.0, 10.0), (20.0, 10.0))
    assert sure.clearance_levels() == [3.25, 3.0]  # 3 m + 2 sigma, rounded up to 0.25 m
    assert lost.clearance_levels() == [8.0, 5.5, 3.0]  # capped at planner.clearance_max_m
    assert max(y for _, y in sure_path) < 14.0  # sure of itself: through the short passage
    assert min(y for _, y in sure_path) > 3.0  # ... the clearance off the bound
    assert max(y for _, y in lost_path) > 36.0  # unsure: the wide one, 8 m off the wall
    assert lost.clearance.clearance_m == 8.0


def _replan_at(p, t_ns, xy, sigma_m, occupancy=None):
    """One planner step with the estimate at `xy` (and a new occupancy map): the path it plans."""
    inbox = [Envelope.wrap(topics.SLAM_POSE, t_ns, PoseEstimate(
        x_m=xy[0], y_m=xy[1], yaw_rad=0.0,
        covariance=tuple(np.diag([sigma_m ** 2, (sigma_m / 2) ** 2, 1e-4]).reshape(-1))))]
    if occupancy is not None:
        inbox.append(Envelope.wrap(topics.SLAM_OCCUPANCY, t_ns, occupancy))
    (path,) = [e.decode() for e in p.step(t_ns, inbox) if e.topic == topics.PATH]
    return path


def test_the_clearance_narrows_only_where_the_wider_one_gives_no_path():
    # the world of the test above: unsure, the vehicle takes the wide northern passage; sure of
    # itself at the first waypoint, it keeps that passage rather than turn back to the short one
    # (a sigma that rose and fell as the vehicle moved made it shuttle between the two)
    occupancy = grid_with([(45.0, 14.0, 55.0, 36.0)])
    p, first, _ = _planned_path(3.0, occupancy, (80.0, 10.0), (20.0, 10.0))
    assert first.waypoint[1] > 30.0 and p.clearance.clearance_m == 8.0
    kept = _replan_at(p, 1, first.waypoint, 0.05)
    assert kept.trigger == "waypoint" and p.clearance_levels() == [3.25, 3.0]
    assert p.clearance.clearance_m == 8.0 and min(y for _, y in kept.path) > 30.0
    # where the wider clearance gives no path (a new map closes the northern passage), it
    # narrows to what the sigma asks
    closed = grid_with([(45.0, 14.0, 55.0, 60.0)])
    narrowed = _replan_at(p, 2, first.waypoint, 0.05, closed)
    assert narrowed.trigger == "blocked" and p.clearance.clearance_m == 3.25, narrowed
    assert min(y for _, y in narrowed.path) < 14.0


def test_a_narrow_passage_is_still_taken_at_a_lower_clearance():
    # one 16 m passage between two walls: 8 m each side does not fit, halfway (5.5 m) does
    walls = grid_with([(45.0, 0.0, 55.0, 40.0), (45.0, 56.0, 55.0, 60.0)])
    p, path, whole = _planned_path(3.0, walls, (80.0, 20.0), (20.0, 20.0))
    assert path.kind == "sd" and p.clearance.clearance_m == 5.5
    pts = polyline_samples(np.array(whole), 0.5)
    assert ClearanceMap(walls, 85, 5.0, (0, 0, 100, 60)).free(pts[1:]).all()


def test_compiled_terms_are_the_numpy_reference_bit_for_bit():
    # terms_of runs in compiled code; CostMap.crossed is the numpy reference it must equal:
    # the same cells, the same count and the same sums to the last bit, on maps of any origin
    # and cell size, paths of one vertex, repeated vertices and samples on cell edges
    rng = np.random.default_rng(12)
    for _trial in range(120):
        logdet = rng.uniform(-8, 5, size=(int(rng.integers(5, 60)), int(rng.integers(5, 60))))
        s = np.exp(logdet / 2.0)
        res = float(rng.choice([0.5, 1.0, 2.0, 2.5]))
        origin = (float(rng.uniform(-30, 30)), float(rng.uniform(-30, 30)))
        cm = CostMap(VirtualMap(0, origin, res, s, np.zeros_like(s), s.copy()))
        paths = [np.cumsum(rng.uniform(-15, 15, size=(rng.integers(1, 14), 2)), axis=0)
                 + rng.uniform(-20, 80, 2) for _ in range(int(rng.integers(1, 9)))]
        paths += [np.array([[5.0, 5.0], [5.0, 5.0], [9.0, 9.0]]),
                  np.array(origin) + np.array([[0.0, 0.0], [10 * res, 0.0], [10 * res, 6 * res]])]
        step = float(rng.choice([0.25, 0.5, 0.7, 1.0]))
        for relative in (False, True):
            pid, cells, lengths = cm.crossed(paths, step)
            cost = cm.logdet[cells] - cm.logdet_min if relative else cm.logdet[cells]
            sums = np.bincount(pid, weights=cost, minlength=len(paths))
            counts = np.bincount(pid, minlength=len(paths))
            got = cm.terms_of(paths, step, relative)
            assert [t.uncertainty for t in got] == sums.tolist()
            assert [t.cells for t in got] == counts.tolist()
            assert [t.length_m for t in got] == lengths.tolist()
    assert cm.terms_of([], 0.5) == [] and not cm._mark.any()
