"""The parts of sonar SLAM, each against what it must compute."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from vmnav.services.sim.geometry import WorldGeometry
from vmnav.services.slam import features, registration
from vmnav.services.slam.backend import Backend, X, rebuild
from vmnav.services.slam.cfar import soca_cfar
from vmnav.services.slam.pcm import LoopCandidate, consistent, max_clique
from vmnav.shared.messages import Factor, PoseGraph
from vmnav.shared.world import load_world


def test_cfar_finds_planted_targets():
    rng = np.random.default_rng(1)
    image = rng.exponential(10.0, (150, 128))
    targets = [(30, 10), (75, 64), (120, 100), (140, 5)]
    for r, c in targets:
        image[r, c] = 200.0
    hits = soca_cfar(image, 12, 3, 1e-3, 60)
    for r, c in targets:
        assert hits[r, c]
    assert hits.sum() - len(targets) <= 2e-3 * image.size  # false alarms stay rare


@pytest.mark.parametrize("pfa", [1e-2, 1e-3])
def test_cfar_false_alarms_are_near_the_configured_rate(pfa):
    # exponential intensities (square-law noise), the model the CA factor assumes; SOCA's
    # smallest-of estimate raises the rate by a known factor (about 1.8 for 12 cells a side)
    noise = np.random.default_rng(2).exponential(20.0, (4000, 128))
    measured = soca_cfar(noise, 12, 3, pfa, 0)[20:-20].mean()
    assert 0.5 * pfa <= measured <= 2.5 * pfa


def _scan(geometry, pose, bearings):
    t, _ = geometry.cast(np.array(pose[:2]), pose[2] + bearings)
    ok = t <= 30.0
    return np.column_stack([t[ok] * np.cos(bearings[ok]), t[ok] * np.sin(bearings[ok])])


def test_registration_recovers_a_known_transform_of_a_simulated_scan_pair():
    geometry = WorldGeometry(load_world("marina"))
    bearings = np.radians(np.linspace(-65, 65, 512))
    a, b = (30.0, 71.0, 0.0), (33.0, 71.5, 0.05)
    source, target = _scan(geometry, b, bearings), _scan(geometry, a, bearings)
    true = gtsam.Pose2(*a).between(gtsam.Pose2(*b))
    truth = np.array([true.x(), true.y(), true.theta()])
    off = (truth[0] - 1.5, truth[1] + 1.0, truth[2] - math.radians(5))
    start, count = registration.sampled_search(source, target, off, 3.0, 0.25,
                                               math.radians(8), math.radians(1), 0.5)
    match = registration.icp(source, target, start, 1.5)
    assert np.hypot(*(np.array(match.pose[:2]) - truth[:2])) < 0.05
    assert abs(match.pose[2] - truth[2]) < math.radians(0.5)
    assert match.fitness > 0.9
    cov = registration.match_covariance(source, target, match, 1.5)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_sampled_search_counts_are_the_points_near_the_target_at_each_shift():
    # the search's counts (cells found per axis, one lookup per shift and point) against the
    # plain count: each point moved by each shift, looked up in the raster if it lands on it
    rng = np.random.default_rng(4)
    target = rng.uniform(-20, 20, (300, 2))
    source = rng.uniform(-60, 60, (120, 2))  # some land off the raster at some shifts
    near, lo, cell = registration._near_target(target, 6.0, 1.5)
    offsets = np.arange(-6.0, 6.0 + 1e-9, 0.5)
    pose = (1.2, -0.7, 0.3)
    counts = registration._counts(source, near, lo, cell, pose, offsets)
    base = registration.transform(source, pose)
    expected = np.zeros((len(offsets), len(offsets)), dtype=int)
    for i, dx in enumerate(offsets):
        for j, dy in enumerate(offsets):
            for x, y in base:
                cx = math.floor((x + dx - lo[0]) / cell)
                cy = math.floor((y + dy - lo[1]) / cell)
                if 0 <= cx < near.shape[0] and 0 <= cy < near.shape[1]:
                    expected[i, j] += bool(near[cx, cy])
    assert expected.min() < expected.max()  # shifts that differ
    np.testing.assert_array_equal(counts, expected)


def test_first_returns_give_one_point_per_beam_at_the_first_surface():
    # beam 3: a return spread over bins 39-41, centred on bin 40.3, and a second one behind it
    image = np.zeros((150, 8))
    image[39:42, 3] = [100.0, 200.0, 130.0]
    image[90:92, 3] = [180.0, 180.0]
    image[70, 5] = 150.0  # beam 5: one bin
    rows, cols = np.nonzero(image)
    centre, beams = features.first_returns(rows, cols, image[rows, cols])
    np.testing.assert_array_equal(beams, [3, 5])
    np.testing.assert_allclose(centre, [(39 * 100 + 40 * 200 + 41 * 130) / 430, 70.0])


def _arc(radius: float, centre: tuple[float, float], lo_deg: float, hi_deg: float, n: int):
    a = np.radians(np.linspace(lo_deg, hi_deg, n))
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


def _rotated_about(point, angle):
    """The pose that rotates the plane by `angle` about `point`."""
    c, s = math.cos(angle), math.sin(angle)
    px, py = point
    return (px - (c * px - s * py), py - (s * px + c * py), angle)


def test_a_heading_prior_settles_the_rotation_an_arc_leaves_free():
    # one arc of a round pen: rotating about the pen's centre keeps it on itself
    rng = np.random.default_rng(3)
    target = _arc(12.5, (15.0, 0.0), 110, 250, 400) + rng.normal(0, 0.05, (400, 2))
    source = _arc(12.5, (15.0, 0.0), 140, 220, 200) + rng.normal(0, 0.05, (200, 2))
    # the true pose is the identity
    start = _rotated_about((15.0, 0.0), math.radians(6))
    free = registration.icp(source, target, start, 1.5, normal_k=20)
    held = registration.icp(source, target, start, 1.5, normal_k=20,
                            heading_prior=(0.0, 1000.0))
    assert math.hypot(*free.pose[:2]) > 0.5  # without it ICP stays anywhere along the arc
    assert math.hypot(*held.pose[:2]) < 0.05 and abs(held.pose[2]) < math.radians(0.2)


def test_restarts_tell_an_ambiguous_match_from_a_determined_one():
    wall = np.column_stack([np.linspace(0, 20, 200), np.full(200, 5.0)])
    corner = np.vstack([wall, np.column_stack([np.full(100, 20.0), np.linspace(5, 15, 100)])])
    for points, determined in ((wall, False), (corner, True)):
        def align(pose, points=points):
            return registration.icp(points, points, pose, 1.5, normal_k=20)

        match = align((0.3, 0.2, 0.0))
        assert registration.restarts_agree(align, match.pose, 1.5, 0.3) is determined


def _pile(centre, radius=0.6, n=24):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


def test_a_rival_alignment_shows_up_where_structure_repeats():
    # a trestle: piles every 10 m; the source sees three of them, the target seven
    target = np.vstack([_pile((10.0 * k, 0.0)) for k in range(-3, 4)])
    source = np.vstack([_pile((10.0 * k, 0.0)) for k in range(-1, 2)])
    assert registration.rival_ratio(source, target, (0.0, 0.0, 0.0), 12.0, 0.5, 0.5, 3.0) > 0.95
    # within a window that the prior keeps shorter than the spacing, the match is unique
    assert registration.rival_ratio(source, target, (0.0, 0.0, 0.0), 6.0, 0.5, 0.5, 3.0) < 0.5
    # a corner of a pier does not repeat (a 3 m slide along its long side keeps 60 %)
    wall = np.column_stack([np.linspace(0, 20, 200), np.full(200, 5.0)])
    corner = np.vstack([wall, np.column_stack([np.full(100, 20.0), np.linspace(5, 15, 100)])])
    assert registration.rival_ratio(corner, corner, (0.0, 0.0, 0.0), 12.0, 0.5, 0.5, 3.0) < 0.75


def _line_estimate(n: int, drift: float = 0.0):
    poses = {k: gtsam.Pose2(3.0 * k, drift * k, 0.0) for k in range(n)}
    return poses.__getitem__


def test_pcm_keeps_true_loops_and_rejects_injected_false_ones():
    est = _line_estimate(60)
    cov = np.diag([0.05, 0.05, 0.001])
    odo = np.diag([0.01, 0.01, 1e-4])

    def loop(i, j, error=(0.0, 0.0, 0.0)):
        true = est(j).between(est(i))
        z = true.compose(gtsam.Pose2(*error))
        return LoopCandidate(i, j, z, cov, i)

    true_loops = [loop(40, 5), loop(41, 6), loop(43, 8), loop(45, 10)]
    false_loops = [loop(44, 20, (5.0, -2.0, 0.3)), loop(50, 2, (-4.0, 3.0, -0.2))]
    pool = true_loops + false_loops
    n = len(pool)
    adjacent = np.zeros((n, n), bool)
    for a in range(n):
        for b in range(a + 1, n):
            adjacent[a, b] = adjacent[b, a] = consistent(pool[a], pool[b], est, odo, 11.34)
    assert max_clique(n, adjacent) == [0, 1, 2, 3]


def _small_graph():
    backend = Backend()
    cov = (0.01, 0, 0, 0, 0.01, 0, 0, 0, 1e-4)
    odo = (0.04, 0, 0, 0, 0.04, 0, 0, 0, 4e-4)
    backend.add_keyframe(0, gtsam.Pose2(0, 0, 0))
    backend.add(Factor(kind="prior", keys=(0,), measurement=(0, 0, 0), covariance=cov))
    for k in range(1, 12):
        theta = k * 0.5
        backend.add_keyframe(k, gtsam.Pose2(5 * math.cos(theta), 5 * math.sin(theta), theta))
        backend.add(Factor(kind="odometry", keys=(k - 1, k),
                           measurement=(5 * math.sin(0.25) * 2, 0.0, 0.5), covariance=odo))
        backend.update()
    backend.add(Factor(kind="loop", keys=(0, 11), measurement=(0.3, -1.0, 5.5 - 2 * math.pi),
                       covariance=cov, robust="cauchy:1.0"))
    backend.update(extra_iterations=2)
    return backend


def test_isam2_marginals_equal_gtsam_marginals_on_the_same_graph():
    backend = _small_graph()
    graph = backend.isam.getFactorsUnsafe()
    # iSAM2's marginals are those of its linearisation point, which trails the estimate by
    # less than the relinearisation threshold
    marginals = gtsam.Marginals(graph, backend.isam.getLinearizationPoint())
    for k in backend.keys:
        np.testing.assert_allclose(backend.marginal(k), marginals.marginalCovariance(X(k)),
                                   rtol=1e-6, atol=1e-12)


def test_a_graph_message_rebuilds_the_identical_gtsam_graph():
    backend = _small_graph()
    msg = PoseGraph(
        keys=tuple(backend.keys), stamps_ns=tuple(range(len(backend.keys))),
        poses=tuple((backend.pose(k).x(), backend.pose(k).y(), backend.pose(k).theta())
                    for k in backend.keys),
        covariances=tuple(tuple(np.reshape(backend.marginal(k), 9)) for k in backend.keys),
        factors=tuple(backend.factors))
    decoded = PoseGraph.decode(msg.encode())  # through the wire format
    graph, values = rebuild(decoded)
    original = backend.isam.getFactorsUnsafe()
    assert graph.size() == original.size() == len(backend.factors)
    assert graph.error(values) == pytest.approx(original.error(backend.estimate), rel=1e-9)
    for i in range(graph.size()):
        assert graph.at(i).equals(original.at(i), 1e-9)
    optimised = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    for k in backend.keys:
        assert optimised.atPose2(X(k)).equals(backend.pose(k), 1e-3)


@pytest.mark.parametrize("stay", [(0,), (0, 2)], ids=["most-move", "few-move"])
def test_moving_submaps_gives_the_map_of_placing_them_at_the_new_poses(stay):
    # most submaps moving: the grid is laid afresh; few: each moved one is taken back and added
    from vmnav.services.slam.occupancy import DeformableOccupancy

    rng = np.random.default_rng(4)
    submaps = {k: (rng.uniform(0, 20, (300, 2)), rng.uniform(0, 20, (60, 2))) for k in range(3)}
    old = {0: (10.0, 10.0, 0.0), 1: (14.0, 11.0, 0.3), 2: (18.0, 12.0, 0.6)}
    new = {0: (10.0, 10.0, 0.0), 1: (14.5, 10.2, 0.35), 2: (19.0, 11.0, 0.7)}
    new = {k: old[k] if k in stay else p for k, p in new.items()}

    def grid():
        return DeformableOccupancy((0.0, 0.0, 50.0, 50.0), 0.2, 0.85, 0.4, 5.0)

    moved, fresh = grid(), grid()
    for k, (free, hits) in submaps.items():
        moved.add(k, old[k], free, hits)
        fresh.add(k, new[k], free, hits)
    assert moved.move(new, 0.1, math.radians(0.5)) == 3 - len(stay)
    np.testing.assert_allclose(moved.log_odds, fresh.log_odds, atol=1e-5)
    # cells only the old placements saw stay observed: `seen` is a superset
    assert (moved.seen >= fresh.seen).all() and (moved.seen != fresh.seen).any()


@pytest.mark.parametrize("stay", [(0,), (0, 2)], ids=["most-move", "few-move"])
def test_a_move_over_budget_waits_for_work_and_then_gives_the_same_map(stay):
    # with a budget of placements per call, a move that needs more is queued: the grid is
    # untouched (and so is a submap added meanwhile) until `work` has done it all, a budget per
    # call; then the grid is the one moving at once gives, to the bit (the same placements in
    # the same order)
    from vmnav.services.slam.occupancy import DeformableOccupancy

    rng = np.random.default_rng(4)
    submaps = {k: (rng.uniform(0, 20, (300, 2)), rng.uniform(0, 20, (60, 2))) for k in range(5)}
    old = {k: (10.0 + 3 * k, 10.0 + k, 0.2 * k) for k in range(4)}
    new = {k: p if k in stay else (p[0] + 0.7, p[1] - 0.5, p[2] + 0.05) for k, p in old.items()}

    def grid():
        occ = DeformableOccupancy((0.0, 0.0, 50.0, 50.0), 0.2, 0.85, 0.4, 5.0)
        for k in range(4):
            occ.add(k, old[k], *submaps[k])
        return occ

    at_once, later = grid(), grid()
    assert at_once.move(new, 0.1, math.radians(0.5)) == later.move(
        new, 0.1, math.radians(0.5), budget=2) == 4 - len(stay)
    at_once.add(4, (30.0, 20.0, 1.0), *submaps[4])
    before = later.log_odds.copy()
    later.add(4, (30.0, 20.0, 1.0), *submaps[4])
    # laid afresh: once for the base layer, once per submap; moved: out and in per submap
    queued = 1 + 5 if len(stay) == 1 else 2 * (4 - len(stay)) + 1
    assert later.pending and later.queued == queued
    np.testing.assert_array_equal(later.log_odds, before)
    calls = 0
    while later.work(2):
        calls += 1
        assert later.queued == max(queued - 2 * calls, 0)
    assert calls == math.ceil(queued / 2) and not later.pending
    np.testing.assert_array_equal(later.log_odds, at_once.log_odds)
    np.testing.assert_array_equal(later.seen, at_once.seen)
    assert later.placed == at_once.placed
    # a move within the budget is done at once, as without one
    assert later.move({**old, 4: (30.0, 20.0, 1.0)}, 0.1, math.radians(0.5),
                      budget=100) == 4 - len(stay)
    assert not later.pending


def test_a_submap_votes_once_per_cell_and_a_hit_outweighs_free():
    from vmnav.services.slam.occupancy import DeformableOccupancy

    rng = np.random.default_rng(5)
    # points dense enough that many share a cell, hits among the free space and off the grid
    free = rng.uniform(-5, 25, (4000, 2))
    hits = np.vstack([free[:50] + 0.01, rng.uniform(-5, 25, (200, 2))])
    pose = (30.0, 2.0, 0.7)
    occ = DeformableOccupancy((0.0, 0.0, 40.0, 30.0), 0.2, 0.85, 0.4, 5.0)
    occ.add(0, pose, free, hits)
    free_t, hits_t = occ.submaps[0]  # what the map keeps: one point per local cell

    def cells(points):
        world = registration.transform(points.astype(float), pose)
        ij = np.floor((world - occ.origin) / occ.res).astype(int)[:, ::-1]
        ok = (ij >= 0).all(axis=1) & (ij[:, 0] < occ.shape[0]) & (ij[:, 1] < occ.shape[1])
        return set(map(tuple, ij[ok]))

    hit_cells, free_cells = cells(hits_t), cells(free_t)
    expected = np.zeros(occ.shape, np.float32)
    for cell in free_cells - hit_cells:
        expected[cell] = -0.4
    for cell in hit_cells:
        expected[cell] = 0.85
    assert len(free_cells & hit_cells) > 20 and len(free_cells) < len(free_t)
    np.testing.assert_array_equal(occ.seen, expected != 0)
    np.testing.assert_allclose(occ.log_odds, expected, atol=1e-6)
    occ.move({0: (29.0, 3.0, 0.9)}, 0.1, 0.01)
    occ.move({0: pose}, 0.1, 0.01)  # and back: every vote taken back exactly once
    np.testing.assert_allclose(occ.log_odds, expected, atol=1e-5)


@pytest.mark.parametrize("base", [False, True], ids=["exploration", "on-a-prior"])
def test_patches_add_up_to_the_whole_grid_at_every_keyframe(base):
    """What SLAM publishes per keyframe (`update`: a whole grid or the window of changed cells),
    patched together as every consumer does, is the whole observed grid `message` gives, cell
    for cell and origin for origin: while the map grows in every direction, submaps move, and
    nothing changes."""
    from vmnav.services.slam.occupancy import DeformableOccupancy
    from vmnav.shared.messages import OccupancyGrid

    rng = np.random.default_rng(11)
    occ = DeformableOccupancy((-20.0, -20.0, 80.0, 60.0), 0.2, 0.85, 0.4, 5.0)
    if base:  # a prior's map under the submaps, as a mission has
        prior = np.full((60, 90), -1, np.int8)
        prior[10:50, 5:80] = rng.integers(0, 101, (40, 75))
        occ.set_base(OccupancyGrid(0, (10.0, 5.0), 0.2, prior))
    held, kinds, poses = None, [], {}
    # a spiral outwards, so that the observed part grows left, right, down and up
    for k in range(24):
        a = 0.9 * k
        poses[k] = (30 + 1.5 * k * math.cos(a), 20 + 1.2 * k * math.sin(a), a)
        if k in (4, 17):  # a loop closure moves the earlier keyframes
            poses = {j: (x + 0.4, y - 0.3, t + 0.01) for j, (x, y, t) in poses.items()}
        occ.move({j: p for j, p in poses.items() if j in occ.placed}, 0.1, math.radians(0.5))
        if k != 13:  # keyframe 13 sees nothing new: an empty patch
            occ.add(k, poses[k], rng.uniform(0, 12, (400, 2)), rng.uniform(0, 12, (40, 2)))
        whole, grid = occ.update(1000 + k, whole_every=7)
        kinds.append(whole)
        before, held = held, grid if whole else held.patched(grid)
        expect = occ.message(1000 + k)
        assert held.stamp_ns == expect.stamp_ns
        assert held.origin_xy == expect.origin_xy, k
        np.testing.assert_array_equal(held.occupancy, expect.occupancy)
        if not whole and grid.occupancy.size:
            # a patch sends the changed cells only, the rest of its window -1
            sent = grid.occupancy != -1
            assert 0 < sent.sum() < expect.occupancy.size / 2
            r = int(round((grid.origin_xy[1] - before.origin_xy[1]) / 0.2))
            c = int(round((grid.origin_xy[0] - before.origin_xy[0]) / 0.2))
            old = np.full(grid.occupancy.shape, -1, np.int8)
            rr, cc = np.nonzero(np.ones_like(sent))
            inside = ((rr + r >= 0) & (rr + r < before.occupancy.shape[0]) & (cc + c >= 0)
                      & (cc + c < before.occupancy.shape[1]))
            old[rr[inside], cc[inside]] = before.occupancy[rr[inside] + r, cc[inside] + c]
            assert (grid.occupancy[sent] != old[sent]).all()
        if k == 13:
            assert not whole and grid.occupancy.size == 0
    # the first is whole, then one every 7th; a loop closure that moves most of the map is a
    # patch too
    runs = "".join("W" if w else "p" for w in kinds).split("W")
    assert kinds[0] and max(map(len, runs)) == 6 and sum(kinds) == 4


def test_a_patch_on_another_lattice_is_refused():
    from vmnav.shared.messages import MessageError, OccupancyGrid

    grid = OccupancyGrid(0, (0.0, 0.0), 0.2, np.zeros((4, 4), np.int8))
    with pytest.raises(MessageError, match="0.5 m cells"):
        grid.patched(OccupancyGrid(1, (0.0, 0.0), 0.5, np.zeros((2, 2), np.int8)))


def test_a_prior_map_laid_under_the_submaps_reads_back_once():
    """`set_base` lays a prior's grid (percent, -1 unseen) in its window only; what the map
    gives back there is the prior (to the percent); a second one is refused."""
    from vmnav.services.slam.occupancy import DeformableOccupancy
    from vmnav.shared.messages import OccupancyGrid

    rng = np.random.default_rng(3)
    first = np.full((60, 90), -1, np.int8)
    first[10:50, 5:80] = rng.integers(1, 100, (40, 75))
    occ = DeformableOccupancy((-20.0, -20.0, 80.0, 60.0), 0.2, 0.85, 0.4, 5.0)
    occ.set_base(OccupancyGrid(0, (10.0, 5.0), 0.2, first))
    got = occ.message(1)
    assert got.origin_xy == pytest.approx((11.0, 7.0))  # the observed part only
    np.testing.assert_allclose(got.occupancy, first[10:50, 5:80], atol=1)
    outside = np.ones(occ.shape, bool)
    outside[135:175, 155:230] = False  # the prior's observed window, x 11-26 m, y 7-15 m
    assert occ.log_odds[~outside].any() and not occ.log_odds[outside].any()
    with pytest.raises(ValueError, match="laid once"):
        occ.set_base(OccupancyGrid(0, (0.0, 0.0), 0.2, first))
