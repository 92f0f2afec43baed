"""Loop closure (services/slam/loops.py) as the SLAM core runs it: candidates gated by the
marginals, a search wide enough for a drifted revisit, and matches of a straight wall accepted
along the one direction they fix."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from vmnav.services.slam import loops, registration
from vmnav.services.slam.loops import LoopCloser, LoopParams
from vmnav.shared.config import load_config

FIXTURES = Path(__file__).parent / "fixtures"
WALL = np.column_stack([np.linspace(0, 20, 200), np.full(200, 5.0)])
CORNER = np.vstack([WALL, np.column_stack([np.full(100, 20.0), np.linspace(5, 15, 100)])])


def _align(points):
    normals = registration.line_normals(points, 20)
    tree = registration.cKDTree(points)

    def align(pose):
        return registration.icp(points, points, pose, 2.0, normals=normals, tree=tree)

    return align, normals, tree


def test_a_wall_fixes_only_the_offset_across_it_and_a_corner_fixes_both():
    for points, rank in ((WALL, 1), (CORNER, 2)):
        align, normals, tree = _align(points)
        match = align((0.3, 0.2, 0.0))
        fixed = registration.constrained_directions(points, points, match.pose, 1.5, normals,
                                                    tree, 0.05)
        assert len(fixed) == rank
        if rank == 1:
            assert abs(abs(fixed[0][1]) - 1.0) < 1e-3  # across the wall: y
            # the match's offset across the wall is right wherever ICP ended along it
            assert abs(match.pose[1]) < 0.05


def test_restarts_and_rivals_judge_a_wall_along_the_direction_it_fixes():
    align, normals, tree = _align(WALL)
    match = align((0.3, 0.2, 0.0))
    fixed = registration.constrained_directions(WALL, WALL, match.pose, 1.5, normals, tree, 0.05)
    # in full, a wall is ambiguous: restarts end anywhere along it, and every slide is a rival
    assert not registration.restarts_agree(align, match.pose, 1.5, 0.3)
    assert registration.rival_ratio(WALL, WALL, match.pose, 8.0, 0.5, 0.5, 3.0) > 0.85
    # along the direction it fixes it is not
    assert registration.restarts_agree(align, match.pose, 1.5, 0.3, fixed)
    assert registration.rival_ratio(WALL, WALL, match.pose, 8.0, 0.5, 0.5, 3.0,
                                    directions=fixed) < 0.5
    # two parallel walls 4 m apart do alias across them
    twin = np.vstack([WALL, WALL + [0.0, 4.0]])
    assert registration.rival_ratio(WALL, twin, match.pose, 8.0, 0.5, 0.5, 3.0,
                                    directions=fixed) > 0.9


# -- a hand-made SLAM state: two laps of a route past structure, the second one drifted


def _structures(rng):
    """Point clouds of a quay wall, a pier with a corner, and a dolphin of piles."""
    parts = [np.column_stack([np.linspace(-10, 130, 1400), np.full(1400, 25.0)]),  # quay wall
             np.column_stack([np.full(120, 60.0), np.linspace(13, 25, 120)]),  # pier side
             np.column_stack([np.linspace(60, 66, 60), np.full(60, 13.0)]),  # pier head
             np.column_stack([np.full(120, 66.0), np.linspace(13, 25, 120)])]
    for cx in (20.0, 24.0, 100.0):
        a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        parts.append(np.column_stack([cx + 0.5 * np.cos(a), 14.0 + 0.5 * np.sin(a)]))
    return np.vstack(parts) + rng.normal(0, 0.05, (sum(len(p) for p in parts), 2))


def _scan(world, pose, rng):
    """What a forward-looking sonar (30 m, +-65 deg) sees from `pose`, in its frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    local = (world - [pose[0], pose[1]]) @ np.array([[c, -s], [s, c]])
    r = np.hypot(local[:, 0], local[:, 1])
    b = np.arctan2(local[:, 1], local[:, 0])
    keep = (r < 30.0) & (np.abs(b) < math.radians(65))
    pts = local[keep]
    pts = pts[rng.random(len(pts)) < 0.5]
    return pts + rng.normal(0, 0.05, pts.shape)


class _View:
    """Keyframes with known true poses, estimated poses and marginals."""

    def __init__(self, truth, estimate, sigmas, scans):
        self.first_key = 0
        self.truth, self.est, self.sigmas, self.scans = truth, estimate, sigmas, scans

    def pose(self, key):
        return gtsam.Pose2(*self.est[key])

    def heading(self, key):
        return self.truth[key][2] + 0.01 * math.sin(key)  # the IMU: a degree or so off

    def marginal(self, key):
        s = self.sigmas[key]
        return np.diag([s**2, s**2, 0.01**2])

    def marginal_bound(self, key):
        return self.marginal(key)

    def submap(self, keys, frame):
        parts = [registration.transform(self.scans[k],
                                        tuple(frame.between(self.pose(k)).translation())
                                        + (frame.between(self.pose(k)).theta(),))
                 for k in keys if len(self.scans[k])]
        return np.vstack(parts) if parts else np.zeros((0, 2))


def _two_laps(drift_m):
    """Eastward along the quay (y = 10), twice; the second lap's estimate is off by drift_m
    along the quay and 1 m across it."""
    rng = np.random.default_rng(4)
    world = _structures(rng)
    xs = np.arange(0.0, 120.0, 3.0)
    truth = [(x, 10.0, 0.0) for x in xs] * 2
    n = len(xs)
    est = truth[:n] + [(x + drift_m, y - 1.0, th) for x, y, th in truth[n:]]
    sigmas = [0.2] * n + [drift_m / 2.0] * n
    scans = [_scan(world, p, rng) for p in truth]
    return _View(truth, est, sigmas, scans), n


def _run(view, params, keys):
    closer = LoopCloser(params)
    for key in keys:
        closer.finish(key, view)
        closer.propose(key, view)
        for _ in range(3):  # some ticks between keyframes
            closer.step()
    closer.finish(keys[-1] + 1, view)
    return closer


def _params(**overrides):
    return LoopParams.from_config(load_config(slam=overrides).slam)


@pytest.fixture(scope="module")
def laps():
    view, n = _two_laps(8.0)
    return view, n, _run(view, _params(), range(n, 2 * n))


def test_a_revisit_drifted_8_m_closes_loops_that_match_the_truth(laps):
    view, n, closer = laps
    assert len(closer.accepted) >= 5
    for loop in closer.accepted:
        true = gtsam.Pose2(*view.truth[loop.j]).between(gtsam.Pose2(*view.truth[loop.i]))
        err = gtsam.Pose2.Logmap(true.between(loop.z))
        sigma = np.sqrt(np.diag(loop.covariance))
        # every loop is within what its factor claims (3 sigma in each tangent direction) ...
        assert np.all(np.abs(err) <= 3 * sigma + 0.05), (err, sigma)
        # ... and those that claim to know the position do know it
        if sigma[:2].max() < 1.0:
            assert math.hypot(err[0], err[1]) < 0.3
    assert sum(np.sqrt(loop.covariance[:2, :2].diagonal()).max() < 1.0
               for loop in closer.accepted) >= 5
    # the old fixed window (6 m) could not reach it
    narrow = _run(view, _params(loop_search_max_m=6.0, loop_gate_sigmas=0.0), range(n, 2 * n))
    assert len(narrow.accepted) < len(closer.accepted)


def test_wall_only_matches_are_accepted_along_the_wall_normal_only(laps):
    view, n, closer = laps
    lone_wall = [c for c in closer.accepted
                 if not 35 <= view.truth[c.i][0] <= 95 and c.covariance[0, 0] > 100.0]
    assert lone_wall, "the quay wall alone gave no loop"
    for loop in lone_wall:
        # along the wall the factor keeps the estimate's own offset (8 m off the truth), and
        # says nothing about it
        est = view.pose(loop.j).between(view.pose(loop.i))
        assert abs(loop.z.x() - est.x()) < 0.1
        assert loop.covariance[0, 0] > 100.0 * loop.covariance[1, 1]


def test_candidates_are_gated_by_the_marginals():
    view, n = _two_laps(8.0)
    view.est = view.est[:n] + [(x, y + 40.0, th) for x, y, th in view.truth[n:]]
    confident = LoopCloser(_params())
    view.sigmas = [0.2] * (2 * n)
    confident.propose(n + 10, view)  # 40 m from lap 1 and sure of it: no candidate
    assert confident.proposed == 0
    unsure = LoopCloser(_params())
    view.sigmas = [0.2] * n + [10.0] * n
    unsure.propose(n + 10, view)
    assert unsure.proposed > 0


def test_one_face_of_a_pier_laid_on_the_other_is_seen_from_the_wrong_side():
    # a pier 6 m wide along x: the old keyframe (at the origin) saw its south face from the
    # south, the new one its north face from the north
    south = np.column_stack([np.linspace(-10, 10, 100), np.full(100, 10.0)])
    north_seen_from_north = np.column_stack([np.linspace(-10, 10, 100), np.full(100, -10.0)])
    normals = registration.line_normals(south, 20)
    tree = registration.cKDTree(south)
    # laying the north face (10 m south of the new sensor) on the south face puts the new
    # sensor at y = 20: beyond the face, on the other side from the old one
    wrong = (0.0, 20.0, 0.0)
    assert registration.score(north_seen_from_north, south, wrong, 0.5, tree).fitness == 1.0
    assert registration.same_side_share(north_seen_from_north, south, wrong, 0.5, normals,
                                        tree) < 0.1
    # the same face seen from the same side again, from 3 m further along
    again = south[20:] - [3.0, 0.0]
    assert registration.same_side_share(again, south, (3.0, 0.0, 0.0), 0.5, normals,
                                        tree) > 0.9


def test_heading_restarts_tell_a_far_patch_from_structure_that_fixes_heading():
    # a 4 m patch of wall 25 m ahead, seen twice (independent noisy samples): ICP turned 2 deg
    # slides the match along the patch (heading and offset trade off) and stays; with a corner
    # close by, it comes back
    rng = np.random.default_rng(0)

    def seen(n):
        points = np.column_stack([np.full(n, 25.0), rng.uniform(-2.0, 2.0, n)])
        return points + rng.normal(0.0, 0.1, points.shape)

    src, tgt = seen(120), seen(200)
    with_corner = (np.vstack([CORNER + rng.normal(0.0, 0.1, CORNER.shape), src]),
                   np.vstack([CORNER + rng.normal(0.0, 0.1, CORNER.shape), tgt]))
    for (source, target), fixes_heading in (((src, tgt), False), (with_corner, True)):
        normals, tree = registration.line_normals(target, 20), registration.cKDTree(target)
        match = registration.icp(source, target, (0.0, 0.0, 0.0), 2.0, normals=normals,
                                 tree=tree)
        match = registration.icp(source, target, match.pose, 0.5, normals=normals, tree=tree)
        checks = list(registration.heading_restart_checks(
            source, target, match.pose, math.radians(2.0), 2.0, 0.5, 0.3, None, normals, tree))
        assert checks == [fixes_heading] * 2


def test_every_verification_says_how_it_ended(laps):
    # `outcomes`: one row per proposed candidate, none left "queued" once PCM has run, and the
    # loops PCM took are among the verified ones
    view, n, closer = laps
    assert len(closer.outcomes) == closer.proposed
    ends = {(k, j): o for k, j, o in closer.outcomes}
    assert "queued" not in ends.values()
    assert set(ends.values()) <= {"target points", "fitness", "same side", "restarts",
                                  "heading restarts", "rivals", "verified"}
    assert all(ends[(c.i, c.j)] == "verified" for c in closer.accepted)
    rejected_by_tests = sum(o in ("same side", "restarts", "heading restarts", "rivals")
                            for o in ends.values())
    assert rejected_by_tests <= closer.rejected


def test_a_match_whose_restarts_agree_across_the_quay_only_is_kept_along_it():
    # a match that fixes both directions by its information (structure behind the quay wall
    # pulls a little along it) but whose restarts come back across the wall only: rejected by
    # default; with restart_one_direction kept as a match of the across-wall direction, its
    # along-wall offset the estimate's own, and right within its sigmas
    view, n = _two_laps(3.0)
    strict = _run(view, _params(), range(n, 2 * n))
    kept = _run(view, _params(loop_restart_one_direction=True), range(n, 2 * n))
    before = {(k, j): o for k, j, o in strict.outcomes}
    after = {(k, j): o for k, j, o in kept.outcomes}
    downgraded = [c for c, o in before.items() if o == "restarts" and after[c] == "verified"]
    assert downgraded
    loops = {(c.i, c.j): c for c in kept.accepted}
    assert any(c in loops for c in downgraded)
    for c in downgraded:
        if c in loops:
            loop = loops[c]
            assert np.linalg.eigvalsh(loop.covariance[:2, :2]).max() > 100.0  # one direction
            true = gtsam.Pose2(*view.truth[loop.j]).between(gtsam.Pose2(*view.truth[loop.i]))
            err = gtsam.Pose2.Logmap(true.between(loop.z))
            assert np.all(np.abs(err) <= 3 * np.sqrt(np.diag(loop.covariance)) + 0.05)


# -- a trestle: pile bents every 18 m, revisited with the estimate one bent off


def _trestle_laps(drift_m, sigma_m):
    """Eastward beside a trestle (bents of four piles every 18 m), twice; the second lap's
    estimate is off by drift_m along it, with marginals of sigma_m."""
    rng = np.random.default_rng(4)
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    world = np.vstack([np.column_stack([bx + 0.5 * np.cos(a), py + 0.5 * np.sin(a)])
                       for bx in np.arange(0.0, 240.0, 18.0) for py in (16.0, 19.0, 22.0, 25.0)])
    world = world + rng.normal(0, 0.05, world.shape)
    xs = np.arange(0.0, 200.0, 3.0)
    truth = [(x, 10.0, 0.0) for x in xs] * 2
    n = len(xs)
    est = truth[:n] + [(x + drift_m, y - 0.5, th) for x, y, th in truth[n:]]
    view = _View(truth, est, [0.2] * n + [sigma_m] * n, [_scan(world, p, rng) for p in truth])
    return view, n


def _worst_error(view, closer):
    worst = 0.0
    for loop in closer.accepted:
        true = gtsam.Pose2(*view.truth[loop.j]).between(gtsam.Pose2(*view.truth[loop.i]))
        err = gtsam.Pose2.Logmap(true.between(loop.z))
        worst = max(worst, math.hypot(err[0], err[1]))
    return worst


def test_the_target_view_is_the_union_of_its_sonar_fans():
    seen = registration.Seen(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, math.pi / 2]]), 30.0,
                             math.radians(65.0))
    lo, cell = np.array([-50.0, -50.0]), 0.5
    raster = seen.raster((200, 200), lo, cell)

    def at(x, y):
        return bool(raster[int((x - lo[0]) / cell), int((y - lo[1]) / cell)])

    assert at(29.0, 0.0) and not at(31.0, 0.0)  # the range, ahead of the first
    assert at(5.0, 10.0) and not at(-5.0, -10.0)  # 63 deg off: in; behind: out
    assert at(10.0, 28.0) and not at(10.0, -28.0)  # the second looks north, not south


def test_a_trestle_one_bent_off_is_ambiguous_even_where_the_view_ends():
    # the estimate is a whole bent (18 m) off, beyond the sampled search (12 m): the search
    # finds the bent nearest the estimate, a wrong match that fits perfectly. The rival test
    # must find the right one, a bent away, and reject. Over a 15 m window it cannot (63 wrong
    # loops); over 30 m it does, except where the shifted source hangs off the end of the
    # target's view and fits only 0.85 as well (7 wrong loops); scored on what the target's
    # sonar saw, every one is rejected
    view, n = _trestle_laps(18.0, 7.0)
    keys = range(n, 2 * n)
    narrow = _run(view, _params(loop_rival_max_m=15.0, loop_rival_in_view=False), keys)
    assert len(narrow.accepted) > 20 and _worst_error(view, narrow) > 17.0
    blind = _run(view, _params(loop_rival_max_m=30.0, loop_rival_in_view=False), keys)
    assert blind.accepted and _worst_error(view, blind) > 17.0
    in_view = _run(view, _params(loop_rival_max_m=30.0, loop_rival_in_view=True), keys)
    assert not in_view.accepted
    assert sum(o == "rivals" for _, _, o in in_view.outcomes) > 50


def test_a_trestle_revisited_within_the_search_closes_right_loops():
    # drifted 6 m, a third of a bent: the sampled search reaches the right match, and the
    # uniqueness test in view keeps it (a match that fixes one direction only is judged over
    # the whole rival window: at 15 m, three loops 3.5 m off got through)
    view, n = _trestle_laps(6.0, 3.0)
    closer = _run(view, _params(loop_rival_max_m=30.0, loop_rival_in_view=True), range(n, 2 * n))
    assert len(closer.accepted) >= 20
    assert _worst_error(view, closer) < 1.0
    narrow = _run(view, _params(loop_rival_max_m=15.0, loop_rival_in_view=True), range(n, 2 * n))
    assert _worst_error(view, narrow) > 3.0



# -- a moored ferry's hull seen from 23 m off: one loop of a held-out world, as SLAM matched it


def test_a_wall_seen_from_afar_is_measured_across_itself_wherever_icp_slid_along_it():
    # keyframe 291 of a ferry terminal's exploration against keyframe 17 a lap before: the
    # source and target in their frames, the match (ICP slid 10.5 m along the hull's side
    # from the estimate, whose offset across it is 2.9 m off) and the truth
    d = np.load(FIXTURES / "hull-loop.npz")
    source, target = d["source"].astype(float), d["target"].astype(float)
    match, estimate, truth = (tuple(map(float, d[k])) for k in ("match", "estimate", "truth"))
    slam = load_config().slam
    p = LoopParams.from_config(slam)
    normals = registration.line_normals(target, slam.normal_neighbors)
    tree = registration.cKDTree(target)
    weight = p.point_sigma_m**2 * p.covariance_inflation / p.heading_sigma_rad**2
    info = registration.constrained_directions(source, target, match, p.icp_max_distance_m,
                                               normals, tree, p.degenerate_ratio,
                                               heading_weight=weight)
    assert len(info) == 1  # the side alone: one direction
    across = registration.wall_direction(source, target, match, p.icp_max_distance_m, normals,
                                         tree, info, loops.WALL_TURN_MAX_RAD)
    tilt = math.degrees(math.acos(min(1.0, abs(info[0] @ across[0]))))
    # with the heading marginalised, the information's direction is tilted by the normals'
    # noise; with it held, it lies across the hull (y in the target's frame) to 3 deg
    assert tilt > 8.0
    assert abs(across[0][1]) > math.cos(math.radians(3.0))
    # kept from the estimate along the free direction, the loop's offset across the side is
    # the match's (0.3 m off) along the side's normal, and metres off along the tilted one
    right = loops.one_direction_position(match[:2], estimate[:2], across)
    tilted = loops.one_direction_position(match[:2], estimate[:2], info)
    assert abs(right[1] - truth[1]) < 1.0
    assert abs(tilted[1] - truth[1]) > 2.5
