"""The virtual map: observations in closed form, split covariance intersection, visibility,
invariance under a rigid motion of the whole graph, and the round trip through MCAP."""

from __future__ import annotations

import dataclasses
import math
import subprocess

import numpy as np
import pytest

from vmnav.services.mapper import sci
from vmnav.services.mapper.builder import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    VirtualMapParams,
    build,
    classify,
    observed_cells,
)
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import OccupancyGrid, PoseGraph, VirtualMap
from vmnav.shared.recording import RecordingWriter, iter_envelopes

from .conftest import VMNAV

P = VirtualMapParams(resolution_m=2.0, prior_sigma_m=3.0, range_m=30.0,
                     aperture_min_rad=math.radians(-65), aperture_max_rad=math.radians(65),
                     sigma_bearing_rad=0.02, sigma_range_m=0.2, occupied_percent=65,
                     free_percent=35, beam_step_rad=math.radians(1.0), ray_step_m=1.0)
PRIOR_LOGDET = math.log(81.0)


def _occupancy(width_m=100.0, height_m=60.0, walls=()) -> OccupancyGrid:
    """A 0.2 m grid, everything seen free, with occupied rectangles (x0, y0, x1, y1)."""
    grid = np.zeros((int(height_m / 0.2), int(width_m / 0.2)), np.int8)
    for x0, y0, x1, y1 in walls:
        grid[int(y0 / 0.2):int(y1 / 0.2), int(x0 / 0.2):int(x1 / 0.2)] = 100
    return OccupancyGrid(0, (0.0, 0.0), 0.2, grid)


def _graph(poses, covs) -> PoseGraph:
    return PoseGraph(keys=tuple(range(len(poses))), stamps_ns=tuple(range(len(poses))),
                     poses=tuple(poses), covariances=tuple(tuple(np.reshape(c, 9)) for c in covs),
                     factors=())


COV = np.diag([0.5, 0.2, 0.01])


def test_one_keyframe_observes_cells_in_closed_form():
    pose = (20.0, 30.0, 0.3)
    vm = build(_graph([pose], [COV]), _occupancy(), P, 0)
    cell = (30 // 2, 40 // 2)  # row, col of a cell ahead of the vehicle
    cx, cy = 41.0, 31.0
    r, a = math.hypot(cx - 20, cy - 30), math.atan2(cy - 30, cx - 20)
    H1 = np.array([[1, 0, -r * math.sin(a)], [0, 1, r * math.cos(a)]])
    H2 = np.array([[-r * math.sin(a), math.cos(a)], [r * math.cos(a), math.sin(a)]])
    c, s = math.cos(0.3), math.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    expected = H1 @ (R @ COV @ R.T) @ H1.T + H2 @ np.diag([0.02**2, 0.2**2]) @ H2.T
    got = np.array([[vm.cov_xx[cell], vm.cov_xy[cell]], [vm.cov_xy[cell], vm.cov_yy[cell]]])
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_split_ci_does_not_double_count_pose_correlated_information():
    d = np.array([[0.8, 0.1, 0.5]])
    zero = np.zeros((1, 3))
    fused_d, fused_i = sci.split_ci(d, zero, d, zero)
    np.testing.assert_allclose(fused_d + fused_i, d, rtol=1e-9)


def test_split_ci_halves_two_independent_copies():
    i = np.array([[0.8, 0.1, 0.5]])
    zero = np.zeros((1, 3))
    fused_d, fused_i = sci.split_ci(zero, i, zero, i)
    np.testing.assert_allclose(fused_d + fused_i, i / 2, rtol=1e-9)


def test_split_ci_is_never_worse_than_the_better_input():
    rng = np.random.default_rng(0)
    for _ in range(200):
        mats = []
        for _ in range(4):
            a = rng.normal(size=(2, 2))
            m = a @ a.T + 0.01 * np.eye(2)
            mats.append(np.array([[m[0, 0], m[0, 1], m[1, 1]]]))
        d1, i1, d2, i2 = mats
        fd, fi = sci.split_ci(d1, i1, d2, i2)
        best = min(sci.det(d1 + i1)[0], sci.det(d2 + i2)[0])
        assert sci.det(fd + fi)[0] <= best * (1 + 1e-9)


def test_cells_out_of_range_outside_the_aperture_or_behind_a_wall_keep_the_prior():
    wall = (40.0, 20.0, 42.0, 40.0)  # a wall across the view, 20 m ahead
    vm = build(_graph([(20.0, 30.0, 0.0)], [COV]), _occupancy(walls=[wall]), P, 0)
    logdet = vm.logdet
    assert logdet[15, 15] < PRIOR_LOGDET  # 10 m ahead: seen
    assert logdet[15, 20] < PRIOR_LOGDET  # the wall's own cell: seen
    assert logdet[15, 24] == pytest.approx(PRIOR_LOGDET)  # behind the wall
    assert logdet[15, 3] == pytest.approx(PRIOR_LOGDET)  # behind the vehicle
    assert logdet[29, 11] == pytest.approx(PRIOR_LOGDET)  # abeam, outside the aperture
    open_vm = build(_graph([(20.0, 30.0, 0.0)], [COV]), _occupancy(), P, 0)
    assert open_vm.logdet[15, 27] == pytest.approx(PRIOR_LOGDET)  # 35 m ahead: out of range
    assert open_vm.logdet[15, 24] < PRIOR_LOGDET  # 29 m ahead, nothing in the way


def test_more_keyframes_never_raise_an_observed_cells_uncertainty():
    poses = [(10.0 + 3 * k, 30.0, 0.0) for k in range(8)]
    covs = [COV * (1 + k) for k in range(8)]
    few = build(_graph(poses[:3], covs[:3]), _occupancy(), P, 0)
    many = build(_graph(poses, covs), _occupancy(), P, 0)
    seen = few.logdet != PRIOR_LOGDET  # a first observation replaces the prior, even if worse
    assert seen.sum() > 100
    assert np.all(many.logdet[seen] <= few.logdet[seen] + 1e-9)


def _rigid(pose, dx, dy, rot):
    c, s = math.cos(rot), math.sin(rot)
    return (c * pose[0] - s * pose[1] + dx, s * pose[0] + c * pose[1] + dy, pose[2] + rot)


def test_moving_the_whole_graph_moves_the_covariances_with_it():
    poses = [(30.0, 40.0, 0.2), (34.0, 41.0, 0.4)]
    covs = [COV, COV * 2]
    base = build(_graph(poses, covs), _occupancy(120, 120), P, 0)
    # translate by whole cells and rotate by 90 degrees about the grid centre (60, 60)
    moved = [_rigid((p[0] - 60, p[1] - 60, p[2]), 64.0, 60.0, math.pi / 2) for p in poses]
    turned = build(_graph(moved, covs), _occupancy(120, 120), P, 0)
    # cell (row i, col j) of the first maps to the cell at rotated centre + (4, 0) m
    for i, j in [(20, 25), (22, 28), (18, 30)]:
        cx, cy = (j + 0.5) * 2 - 60, (i + 0.5) * 2 - 60
        nx, ny = -cy + 64.0, cx + 60.0
        ti, tj = int(ny // 2), int(nx // 2)
        a = np.array([[base.cov_xx[i, j], base.cov_xy[i, j]], [base.cov_xy[i, j],
                                                               base.cov_yy[i, j]]])
        b = np.array([[turned.cov_xx[ti, tj], turned.cov_xy[ti, tj]],
                      [turned.cov_xy[ti, tj], turned.cov_yy[ti, tj]]])
        R = np.array([[0.0, -1.0], [1.0, 0.0]])
        np.testing.assert_allclose(b, R @ a @ R.T, rtol=1e-9, atol=1e-12)


def test_classes_come_from_max_pooling_the_fine_grid():
    grid = np.full((20, 20), -1, np.int8)
    grid[0:10, 0:10] = 0  # seen free
    grid[3, 3] = 90  # one occupied fine cell
    grid[15, 15] = 20  # one free fine cell in an otherwise unknown block
    classes, _ = classify(OccupancyGrid(0, (0.0, 0.0), 0.2, grid), 2.0, 65, 35)
    assert classes.tolist() == [[OCCUPIED, UNKNOWN], [UNKNOWN, FREE]]


def test_observed_cells_stop_at_the_first_occupied_cell_of_each_beam():
    classes = np.zeros((30, 50), np.int8)
    classes[15, 20] = OCCUPIED
    cells = observed_cells((20.0, 31.0, 0.0), classes, (0.0, 0.0), P)
    assert 15 * 50 + 20 in cells and 15 * 50 + 21 not in cells


def test_a_virtual_map_round_trips_through_mcap(tmp_path):
    vm = build(_graph([(20.0, 30.0, 0.3)], [COV]), _occupancy(), P, 5)
    path = tmp_path / "vm.mcap"
    writer = RecordingWriter(path)
    writer.write(Envelope("map/virtual", 5, vm.encode(), "mapper", 0))
    writer.close()
    (env,) = list(iter_envelopes(path))
    back: VirtualMap = env.decode()
    np.testing.assert_array_equal(back.cov_xy, vm.cov_xy)
    np.testing.assert_array_equal(back.logdet, vm.logdet)
    np.testing.assert_array_equal(back.cell_classes(), vm.cell_classes())
    assert back.origin_xy == vm.origin_xy and back.resolution_m == 2.0


def test_vmap_command_builds_writes_and_draws(tmp_path):
    from .test_explore import explore

    record = tmp_path / "e.mcap"
    explore(record, "inproc", sim_s=40.0)
    proc = subprocess.run([*VMNAV, "vmap", str(record), "--out", str(tmp_path / "v.mcap")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (env,) = list(iter_envelopes(tmp_path / "v.mcap"))
    vm: VirtualMap = env.decode()
    assert (vm.logdet < PRIOR_LOGDET - 1e-9).sum() > 50
    assert (tmp_path / "v.png").stat().st_size > 10_000
    bad = subprocess.run([*VMNAV, "vmap", str(tmp_path / "v.mcap")], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 1 and "no slam/graph" in bad.stderr


def _graph_envelope(poses, stamp):
    return Envelope.wrap("slam/graph", stamp, _graph(poses, [COV] * len(poses)))


@pytest.mark.parametrize(("rebuild", "maps"), [(False, 1), (True, 2)])
def test_the_mapper_builds_once_unless_told_to_rebuild(rebuild, maps):
    from vmnav.services.mapper.core import Mapper

    mapper = Mapper("mapper", P, rebuild)
    occ = Envelope.wrap("slam/occupancy", 0, _occupancy())
    published = []
    published += mapper.step(0, [])
    published += mapper.step(1, [_graph_envelope([(20.0, 30.0, 0.0)], 1), occ])
    published += mapper.step(2, [])
    published += mapper.step(3, [_graph_envelope([(20.0, 30.0, 0.0), (23.0, 30.0, 0.0)], 3)])
    vms = [e for e in published if e.topic == "map/virtual"]
    assert len(vms) == maps
    assert [e.topic for e in published if e.topic != "map/virtual"] == ["mapper/timing"] * maps


def test_a_priors_map_built_ahead_is_the_one_built_at_the_first_step():
    # the mapper builds the prior's map when it is made (start-up), and sends it at its first
    # step as that step would have built it; a graph that comes before is built from instead
    from vmnav.services.mapper.core import Mapper

    prior = (_graph([(20.0, 30.0, 0.0), (40.0, 28.0, 0.5)], [COV] * 2),
             _occupancy(walls=[(60.0, 0.0, 62.0, 60.0)]))
    sent = Mapper("mapper", P, False, prior).step(7, [])
    vm = [e for e in sent if e.topic == "map/virtual"]
    expected = build(*prior, P, 7)
    assert len(vm) == 1 and vm[0].stamp_ns == 7 and vm[0].payload == expected.encode()
    newer = _graph_envelope([(20.0, 30.0, 0.0), (70.0, 30.0, 0.0)], 5)
    sent = Mapper("mapper", P, False, prior).step(7, [newer])
    vm = [e for e in sent if e.topic == "map/virtual"]
    assert vm[0].payload == build(newer.decode(), prior[1], P, 7).encode() != expected.encode()


def test_the_priors_map_is_kept_beside_it_and_read_back_only_for_the_same_inputs(tmp_path):
    from vmnav.services.mapper import prior_map as pm

    recording = tmp_path / "explore-x-0.mcap"
    graph = _graph([(20.0, 30.0, 0.0), (40.0, 28.0, 0.5)], [COV] * 2)
    occ = _occupancy(walls=[(60.0, 0.0, 62.0, 60.0)])
    built = build(graph, occ, P, 0).encode()
    assert pm.prior_map(recording, graph, occ, P).encode() == built  # built, and kept
    kept = pm.cache_path(recording)
    assert kept.is_file()
    stamp = kept.stat().st_mtime_ns
    assert pm.prior_map(recording, graph, occ, P).encode() == built  # read back: the same bytes
    assert kept.stat().st_mtime_ns == stamp
    # other parameters, or another prior: built again (and kept in place of the old)
    other = dataclasses.replace(P, prior_sigma_m=4.0)
    assert (pm.prior_map(recording, graph, occ, other).encode()
            == build(graph, occ, other, 0).encode() != built)
    assert pm.inputs_digest(graph, occ, other) != pm.inputs_digest(graph, occ, P)
    moved = _graph([(20.0, 30.0, 0.0), (41.0, 28.0, 0.5)], [COV] * 2)
    assert pm.prior_map(recording, moved, occ, P).encode() == build(moved, occ, P, 0).encode()
    kept.write_bytes(b"not an npz")  # a damaged copy is built again
    assert pm.prior_map(recording, graph, occ, P).encode() == built
