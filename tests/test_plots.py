"""The pictures read at a glance: legends beside the map, not on it; unobserved cells apart from
the colour scale; one colour per path in every picture; what the marks mean in the legend."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgba

from vmnav.cli import plots
from vmnav.shared.analysis import MissionTrace, RunData, Track
from vmnav.shared.config import load_config
from vmnav.shared.messages import Candidate, Candidates, Factor, PoseGraph, VirtualMap
from vmnav.shared.world import load_world

POOL = load_world(str(Path(__file__).parent / "fixtures" / "pool.toml"))
PRIOR = 4 * float(np.log(3.0))  # log det of Sigma_0 = 9 I


def _vmap() -> VirtualMap:
    rows, cols = 25, 40  # 2 m cells over the 80 x 50 m pool
    xx = np.full((rows, cols), 9.0)
    xx[:, :20] = 0.05  # the west half observed, the east half still at the prior
    classes = np.zeros((rows, cols), dtype=np.int8)
    classes[:, 20:] = -1
    classes[10, 5:8] = 1
    return VirtualMap(0, (0.0, 0.0), 2.0, xx, np.zeros_like(xx), xx.copy(), classes)


def _trace() -> MissionTrace:
    n = 50
    xy = np.column_stack([np.linspace(10, 60, n), np.full(n, 10.0)])
    est = np.column_stack([xy + 0.3, np.zeros(n)])
    return MissionTrace(np.arange(n, dtype=np.int64) * 10**9, xy[:, 0] - 10, est,
                        np.tile(np.diag([0.1, 0.1, 0.01]), (n, 1, 1)),
                        np.column_stack([xy, np.zeros(n)]))


def _candidates() -> Candidates:
    pr = Candidate(kind="pr", waypoint=(30.0, 20.0), heading_rad=0.5,
                   path=((10.0, 10.0), (30.0, 20.0), (60.0, 10.0)), uncertainty=-5.0,
                   length_m=60.0, utility=-170.0)
    sd = Candidate(kind="sd", waypoint=(35.0, 10.0), heading_rad=0.0,
                   path=((10.0, 10.0), (35.0, 10.0), (60.0, 10.0)), uncertainty=3.0,
                   length_m=50.0, utility=-153.0)
    return Candidates(replan=1, strategy="vm", candidates=(pr, sd), chosen=0)


def _lines(fig: plt.Figure, label_start: str) -> list:
    return [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith(label_start)]


def _labels(fig: plt.Figure) -> list[str]:
    return [t.get_text() for t in fig.legends[0].get_texts()]


@pytest.fixture
def mission_fig():
    fig = plots.mission_figure(_vmap(), POOL, _trace(), _candidates(), "test", 15.0,
                               5 * 10**9, PRIOR)
    fig.canvas.draw()
    yield fig
    plt.close(fig)


def test_the_legend_sits_beside_the_map_not_on_it(mission_fig):
    legend = mission_fig.legends[0].get_window_extent()
    assert not legend.overlaps(mission_fig.axes[0].get_window_extent())


def test_unobserved_cells_are_apart_from_the_colour_scale(mission_fig):
    image = mission_fig.axes[0].images[0]
    assert image.get_clim()[1] < PRIOR  # the scale ends at the worst observed cell
    assert int(np.ma.getmaskarray(image.get_array()).sum()) == 25 * 20  # the prior's cells
    assert "not observed (at the prior)" in _labels(mission_fig)
    bar_label = mission_fig.axes[1].get_ylabel()
    assert "log det" in bar_label and "m^4" not in bar_label


def test_every_mark_of_the_mission_picture_is_in_its_legend(mission_fig):
    labels = _labels(mission_fig)
    for needle in ("chosen candidate of replan 1", "other candidates of replan 1",
                   "shortest-distance target", "place-revisiting target, arrow",
                   "vehicle (estimate) at replan 1, t = 5 s", "95 % confidence ellipses",
                   "true path", "estimated path"):
        assert any(label.startswith(needle) for label in labels), needle
    # the chosen candidate is a band wider than the true path with its edge: it shows around it
    (chosen,) = _lines(mission_fig, "chosen candidate")
    (truth,) = _lines(mission_fig, "true path")
    assert chosen.get_linewidth() > 3.2 > truth.get_linewidth()


def _run() -> tuple[RunData, PoseGraph]:
    n = 200
    stamps = np.arange(n, dtype=np.int64) * 2 * 10**7
    xy = np.column_stack([np.linspace(10, 60, n), np.full(n, 10.0)])
    truth = Track(stamps, xy, np.zeros(n))
    est = Track(stamps, xy + 0.5, np.zeros(n))
    dvl = np.column_stack([stamps, np.full(n, 1.0), np.zeros(n)])
    imu = np.column_stack([stamps[::7], np.zeros(len(stamps[::7])), np.zeros(len(stamps[::7]))])
    poses = np.column_stack([xy[::10], np.zeros(len(xy[::10]))])
    run = RunData(load_config(), truth, est, dvl, imu, poses, False)
    cov = tuple([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    keys = tuple(range(6))
    graph = PoseGraph(keys=keys, stamps_ns=keys, poses=tuple((10.0 * k, 10.0, 0.0) for k in keys),
                      covariances=(cov,) * 6,
                      factors=tuple(Factor(kind="loop", keys=(a, b), measurement=(1.0, 0, 0),
                                           covariance=cov) for a, b in ((0, 4), (1, 5))))
    return run, graph


def test_plot_draws_loop_closures_dead_reckoning_and_a_coverage_scale():
    run, graph = _run()
    fig = plots.run_figure(run, POOL, graph)
    try:
        loops = [ln for ln in fig.axes[0].get_lines()  # (the goals are red crosses, no line)
                 if to_rgba(ln.get_color()) == to_rgba(plots.LOOP) and ln.get_linestyle() == "-"
                 and len(ln.get_xdata()) == 2]
        assert len(loops) == 2
        assert _lines(fig, "dead reckoning") and _lines(fig, "SLAM estimate")
        assert "sonar images" in fig.axes[1].get_ylabel()  # the coverage has a colour bar
        assert fig.axes[0].images[0].get_array().max() > 0
    finally:
        plt.close(fig)


def test_a_path_keeps_its_colour_from_picture_to_picture(mission_fig):
    run, graph = _run()
    fig = plots.run_figure(run, POOL, graph)
    vfig = plots.vmap_figure(_vmap(), POOL, _trace().estimate[:, :2], PRIOR)
    try:
        for f, truth, estimate in ((fig, "true path", "SLAM estimate"),
                                   (mission_fig, "true path", "estimated path")):
            assert to_rgba(_lines(f, truth)[0].get_color()) == to_rgba(plots.TRUTH)
            assert to_rgba(_lines(f, estimate)[0].get_color()) == to_rgba(plots.ESTIMATE)
        assert to_rgba(_lines(vfig, "keyframes")[0].get_color()) == to_rgba(plots.ESTIMATE)
    finally:
        plt.close(fig)
        plt.close(vfig)


def test_the_virtual_map_picture_spans_the_world_and_tells_occupied_from_unobserved():
    fig = plots.vmap_figure(_vmap(), POOL, np.zeros((0, 2)), PRIOR)
    try:
        ax = fig.axes[0]
        assert ax.get_xlim() == (0.0, 80.0) and ax.get_ylim() == (0.0, 50.0)
        assert ax.get_xlabel() == "x (m, east)" and ax.get_ylabel() == "y (m, north)"
        labels = _labels(fig)
        assert "not observed (at the prior)" in labels
        assert any(label.startswith("occupied") for label in labels)
        occupied = ax.images[2]  # over the map and the unobserved cells
        assert int((~np.ma.getmaskarray(occupied.get_array())).sum()) == 3
    finally:
        plt.close(fig)
