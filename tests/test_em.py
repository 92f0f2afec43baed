"""The EM baseline's parts on a hand-made graph and map: keyframes and factors predicted along a
path, propagation against gtsam.Marginals, the incremental virtual map against a full rebuild,
and a constructed choice between a revisit and open water."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from vmnav.services.mapper import builder, sci
from vmnav.services.planner.em import EmStrategy, MapPoints, predict_factors, predict_keyframes
from vmnav.services.planner.propagation import Propagator
from vmnav.services.planner.service import em_params
from vmnav.services.planner.strategies import Beliefs, choose
from vmnav.shared.config import load_config
from vmnav.shared.messages import Factor, OccupancyGrid, PoseGraph

from .conftest import fresh_python

X = gtsam.symbol_shorthand.X
WALL_Y = 50.0


def occupancy(extra: tuple[float, float, float, float] | None = None) -> OccupancyGrid:
    """120 m x 80 m seen free, a wall along y = 50 from x = 10 to 70 (and `extra` box)."""
    res, x0, y0 = 0.2, -20.0, -20.0
    occ = np.zeros((int(80 / res), int(120 / res)), np.int8)

    def box(xa: float, ya: float, xb: float, yb: float) -> None:
        occ[int(round((ya - y0) / res)):int(round((yb - y0) / res)),
            int(round((xa - x0) / res)):int(round((xb - x0) / res))] = 100

    box(10.0, WALL_Y, 70.0, WALL_Y + 1.0)
    if extra is not None:
        box(*extra)
    return OccupancyGrid(0, (x0, y0), res, occ)


def cov9(sigmas) -> tuple[float, ...]:
    return tuple(np.diag(np.square(sigmas)).reshape(-1))


def chain_graph() -> PoseGraph:
    """Keyframes 0-19 along the wall (y = 40, heading east) from a tight prior, then 20-39
    away from it by odometry alone (south, then west to (40, 0)): the last is badly
    localised, and far from anything it could match."""
    poses = [(10.0 + 3 * k, 40.0, 0.0) for k in range(20)]
    poses += [(70.0, 40.0 - 4 * (k - 19), -math.pi / 2) for k in range(20, 30)]
    poses += [(70.0 - 3 * (k - 29), 0.0, math.pi) for k in range(30, 40)]
    factors = [Factor(kind="prior", keys=(0,), measurement=poses[0],
                      covariance=cov9((0.1, 0.1, 0.01)))]
    for k in range(1, len(poses)):
        z = gtsam.Pose2(*poses[k - 1]).between(gtsam.Pose2(*poses[k]))
        factors.append(Factor(kind="odometry", keys=(k - 1, k),
                              measurement=(z.x(), z.y(), z.theta()),
                              covariance=cov9((0.2, 0.2, 0.02))))
    draft = PoseGraph(keys=tuple(range(40)), stamps_ns=tuple(range(40)), poses=tuple(poses),
                      covariances=tuple(cov9((1, 1, 1)) for _ in poses), factors=tuple(factors))
    prop = Propagator(draft)
    return draft.model_copy(update={"covariances": tuple(tuple(c.reshape(-1))
                                                          for c in prop.sigma)})


@pytest.fixture(scope="module")
def params():
    cfg = load_config(slam={"heading_sigma_rad": 0.0})
    return dataclasses.replace(em_params(cfg), min_points=15)  # 50 points to match


OPEN_WATER = np.array([[40.0, 0.0], [5.0, 0.0]])
REVISIT = np.array([[40.0, 0.0], [30.0, 38.0], [60.0, 38.0]])


def in_view_by_hand(points: np.ndarray, pose, p) -> np.ndarray:
    out = []
    for x, y in points:
        r = math.hypot(x - pose[0], y - pose[1])
        b = math.atan2(y - pose[1], x - pose[0]) - pose[2]
        b = math.atan2(math.sin(b), math.cos(b))
        out.append(r <= p.range_m and p.aperture_min_rad <= b <= p.aperture_max_rad)
    return np.array(out, dtype=bool)


def test_keyframes_by_the_slams_rule():
    straight = predict_keyframes(np.array([[0.0, 0.0], [30.0, 0.0]]), (0.0, 0.0, 0.0),
                                 3.0, math.radians(30), 0.5)
    assert straight[:, 0] == pytest.approx(np.arange(3.0, 31.0, 3.0))
    assert np.allclose(straight[:, 1:], 0.0)
    # a right-angle turn: a keyframe where the heading turns, then every 3 m again
    turn = predict_keyframes(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 10.0]]), (0.0, 0.0, 0.0),
                             3.0, math.radians(30), 0.5)
    assert turn[0] == pytest.approx((3.0, 0.0, 0.0))
    assert turn[1] == pytest.approx((4.0, 0.5, math.pi / 2))
    assert turn[-1][:2] == pytest.approx((4.0, 10.0))  # the path's end is one
    assert np.all(np.diff(turn[1:, 1]) <= 3.0 + 1e-9)


def test_icp_only_where_points_are_visible_and_loops_to_the_keyframe_that_sees_most(params):
    g, occ = chain_graph(), occupancy()
    points = MapPoints.of(occ, params.occupied_percent, params.point_voxel_m)
    assert len(points.xy) > 100 and np.all(np.abs(points.xy[:, 1] - 50.5) < 0.6)
    threshold = params.min_points / params.p_detect
    for path in (OPEN_WATER, REVISIT):
        poses = predict_keyframes(path, g.poses[-1], params.keyframe_distance_m,
                                  params.keyframe_angle_rad, params.step_m)
        pred = predict_factors(g, poses, points, params)
        assert pred.keys == tuple(range(40, 40 + len(poses)))
        odometry = [f.keys for f in pred.factors if f.kind == "odometry"]
        assert odometry == [(k - 1, k) for k in pred.keys]
        icp = {k for _, k in pred.icp}
        for key, pose in zip(pred.keys, poses, strict=True):
            count = int(in_view_by_hand(points.xy, pose, params).sum())
            assert (key in icp) == (count >= threshold), (key, count)
        loops = {f.keys[1]: f for f in pred.factors if f.kind == "loop"}
        if path is OPEN_WATER:
            assert not icp and not loops
            continue
        assert len(icp) >= 5 and len(loops) >= 5
        for key, f in loops.items():
            pose = poses[key - 40]
            assert abs(pose[1] - 38.0) < 1e-6 and abs(pose[2]) < 1e-6  # on the leg by the wall
            j = f.keys[0]
            assert 0 <= j < 20  # a prior keyframe by the wall, not one of the chain away
            seen = points.xy[in_view_by_hand(points.xy, pose, params)]
            counts = {k: int(in_view_by_hand(seen, g.poses[k], params).sum()) for k in range(40)
                      if math.dist(g.poses[k][:2], pose[:2]) <= params.loop_search_radius_m
                      and abs(g.poses[k][2] - pose[2]) <= params.loop_max_heading_rad}
            assert counts[j] == max(counts.values()) and abs(g.poses[j][0] - pose[0]) <= 1.5
            # the measurement is the predicted relative pose, the noise the loop's / p_detect
            z = gtsam.Pose2(*g.poses[j]).between(gtsam.Pose2(*pose))
            assert f.measurement == pytest.approx((z.x(), z.y(), z.theta()), abs=1e-9)
            assert np.reshape(f.covariance, (3, 3)) == pytest.approx(
                params.loop_cov / params.p_detect)


def test_propagated_marginals_equal_gtsam_marginals_of_the_combined_graph(params):
    g, occ = chain_graph(), occupancy()
    points = MapPoints.of(occ, params.occupied_percent, params.point_voxel_m)
    prop = Propagator(g)
    for path in (OPEN_WATER, REVISIT):
        poses = predict_keyframes(path, g.poses[-1], params.keyframe_distance_m,
                                  params.keyframe_angle_rad, params.step_m)
        pred = predict_factors(g, poses, points, params)
        # the oracle: the graph and the predicted factors added by hand, gtsam.Marginals
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k, pose in zip(list(g.keys) + list(pred.keys),
                           list(g.poses) + [tuple(q) for q in poses], strict=True):
            values.insert(X(k), gtsam.Pose2(*pose))
        for f in list(g.factors) + list(pred.factors):
            model = gtsam.noiseModel.Gaussian.Covariance(np.reshape(f.covariance, (3, 3)))
            z = gtsam.Pose2(*f.measurement)
            if f.kind == "prior":
                graph.add(gtsam.PriorFactorPose2(X(f.keys[0]), z, model))
            else:
                graph.add(gtsam.BetweenFactorPose2(X(f.keys[0]), X(f.keys[1]), z, model))
        marginals = gtsam.Marginals(graph, values)
        expected = np.array([marginals.marginalCovariance(X(k))
                             for k in list(g.keys) + list(pred.keys)])
        got = prop.marginals(pred)
        assert got.shape == expected.shape
        assert np.abs(got - expected).max() <= 1e-9 * np.abs(expected).max()
        if path is REVISIT:  # the loops reach back: the chain away from the wall improves
            assert np.linalg.det(got[39]) < 0.5 * np.linalg.det(prop.sigma[39])
        else:  # odometry alone changes nothing behind it
            assert np.abs(got[:40] - prop.sigma).max() < 1e-9


def test_em_prefers_the_revisit_and_predicts_a_lower_final_uncertainty(params):
    g, occ = chain_graph(), occupancy()
    em = EmStrategy(params)
    beliefs = Beliefs(graph=g, occupancy=occ)
    scored = em.score([OPEN_WATER, REVISIT], beliefs)
    assert choose(scored) == 1
    assert scored[1].terms.length_m > scored[0].terms.length_m + 30  # despite 30 m more
    open_water, revisit = (em.evaluate(p, beliefs) for p in (OPEN_WATER, REVISIT))
    assert revisit.utility == scored[1].utility
    d = [np.linalg.det(e.final_covariance[:2, :2]) for e in (open_water, revisit)]
    assert d[1] < 0.25 * d[0]
    # U_EM: the sum of log det over every cell of the rebuilt map, minus alpha per metre
    for e, path in ((open_water, OPEN_WATER), (revisit, REVISIT)):
        length = float(np.hypot(*np.diff(path, axis=0).T).sum())
        assert e.utility == pytest.approx(-e.snapshot.logdet.sum() - 3.0 * length)
    # or, as Bruce's code sums, over the cells not known to be free water only (here: the wall
    # the prior saw well already, so the revisit gains too little for its 34 m)
    counted = builder.Grid.of(occ, params.vmap).classes.reshape(-1) != builder.FREE
    assert 0 < counted.sum() < counted.size
    bruce = EmStrategy(dataclasses.replace(params, cells="non-free"))
    e = bruce.evaluate(REVISIT, beliefs)
    assert e.utility == pytest.approx(-e.snapshot.logdet[counted].sum() - 3.0 * e.terms.length_m)


def test_compiled_kernels_are_ready_before_the_first_evaluation():
    """A fresh interpreter: after `compile_kernels` (the planner calls it with its first
    roadmap), the first evaluation compiles nothing more, so a fresh install's first EM replan
    does not count compiling as evaluation."""
    code = ("import dataclasses\n"
            "from tests.test_em import chain_graph, occupancy, OPEN_WATER, REVISIT\n"
            "from vmnav.services.mapper import sci\n"
            "from vmnav.services.planner.em import EmStrategy\n"
            "from vmnav.services.planner.service import em_params\n"
            "from vmnav.services.planner.strategies import Beliefs\n"
            "from vmnav.shared.config import load_config\n"
            "def counts():\n"
            "    return [len(getattr(sci, n).signatures) for n in sorted(dir(sci))\n"
            "            if hasattr(getattr(sci, n), 'signatures')]\n"
            "cfg = load_config(slam={'heading_sigma_rad': 0.0})\n"
            "em = EmStrategy(dataclasses.replace(em_params(cfg), min_points=15))\n"
            "assert not any(counts())\n"
            "em.compile_kernels()\n"
            "warm = counts()\n"
            "em.score([OPEN_WATER, REVISIT], Beliefs(graph=chain_graph(), occupancy=occupancy()))\n"
            "print(any(warm), warm == counts())\n")
    assert fresh_python(code).split() == ["True", "True"]


def test_incremental_map_equals_a_full_rebuild(params):
    g, occ = chain_graph(), occupancy()
    exact = EmStrategy(dataclasses.replace(params, marginal_tolerance=0.0))
    beliefs = Beliefs(graph=g, occupancy=occ)
    grid = builder.Grid.of(occ, params.vmap)
    for path in (REVISIT, OPEN_WATER):
        e = exact.evaluate(path, beliefs)
        keys = tuple(g.keys) + e.prediction.keys
        poses = tuple(g.poses) + tuple(map(tuple, e.prediction.poses))
        full = builder.IncrementalMap(grid, params.vmap).build(keys, poses, e.covariances)
        assert np.array_equal(e.snapshot.total, full.total)
        assert np.array_equal(e.snapshot.logdet, full.logdet)
        # with the default tolerance, only keyframes that moved noticeably are fused again
        approx = EmStrategy(params).evaluate(path, beliefs)
        assert np.abs(approx.snapshot.logdet - full.logdet).max() < 0.05
    # and the compiled fusion builds the mapper's map, to rounding
    mapper = builder.build(g, occ, params.vmap, 0)
    mine = builder.IncrementalMap(grid, params.vmap).build(
        g.keys, g.poses, np.reshape(g.covariances, (-1, 3, 3)))
    total = np.stack([mapper.cov_xx.reshape(-1), mapper.cov_xy.reshape(-1),
                      mapper.cov_yy.reshape(-1)], -1)
    assert np.allclose(mine.total, total, rtol=1e-9, atol=1e-12)


def test_a_newer_occupancy_map_updates_only_what_it_changes(params):
    g = chain_graph()
    covs = np.reshape(g.covariances, (-1, 3, 3))
    first = builder.Grid.of(occupancy(), params.vmap)
    m = builder.IncrementalMap(first, params.vmap)
    base = m.build(g.keys, g.poses, covs)
    # a new obstacle in front of the keyframes along the wall hides cells behind it
    newer = builder.Grid.of(occupancy(extra=(30.0, 43.0, 34.0, 45.0)), params.vmap)
    assert m.regrid(newer)
    again = m.update(base, g.keys, g.poses, covs)
    fresh = builder.IncrementalMap(newer, params.vmap).build(g.keys, g.poses, covs)
    assert np.array_equal(again.total, fresh.total)
    assert not np.array_equal(base.total, fresh.total)


def test_compiled_split_ci_is_split_ci_to_the_bit():
    rng = np.random.default_rng(0)
    n = 500

    def spd() -> np.ndarray:
        a = rng.normal(size=(n, 2, 2)) * rng.uniform(0.05, 3.0, size=(n, 1, 1))
        m = a @ a.transpose(0, 2, 1) + 1e-3 * np.eye(2)
        return np.stack([m[:, 0, 0], m[:, 0, 1], m[:, 1, 1]], -1)

    d1, i1, d2, i2 = spd(), spd(), spd(), spd()
    want_d, want_i = sci.split_ci(d1, i1, d2, i2)
    dep, ind = d1.copy(), i1.copy()
    sci.fuse_into(dep, ind, np.ones(n, dtype=bool), np.arange(n), d2, i2, sci.WEIGHTS)
    assert np.array_equal(dep, want_d) and np.array_equal(ind, want_i)
