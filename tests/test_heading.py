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
