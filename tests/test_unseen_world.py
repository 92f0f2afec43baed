"""SLAM on a world nobody tuned on: the lock-and-dam fixture (a dam, a spillway's gate piers, a
lock's guide wall and approach, mooring cells), explored with its route driven twice. Slow (a
1.2 km exploration): CI runs it with `-m slow`.

What it guards of the prior-quality bar: every accepted loop is right along what it measures,
the graph's and the online estimate's uncertainty are honest (mean NEES 0.3-3), and the final
graph beats dead reckoning, in RMSE and in shape (ATE). The bar's "3x below dead reckoning" is
not asserted: on this world and seed the graph's RMSE is 2.48 m against dead reckoning's 2.56 m,
and its ATE 0.70 m against 1.35 m (README, "The priors", gives seeds 0-2)."""

from __future__ import annotations

from pathlib import Path

import pytest

from vmnav.shared.analysis import slam_report
from vmnav.shared.missions import explore_config
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

pytestmark = pytest.mark.slow

LOCK = str(Path(__file__).parent / "fixtures" / "lock-and-dam.toml")


def test_slam_on_an_unseen_world_closes_right_loops_with_honest_uncertainty(tmp_path):
    path = tmp_path / "lock.mcap"
    result = launch("explore", graph("explore"), explore_config(LOCK, 0, 3600.0), "inproc", path)
    assert result.status is not None and result.status.state == "reached"
    report = slam_report(path)
    assert report.loops_accepted >= 20
    assert report.worst_loop_error_m < 1.0
    assert 0.3 <= report.mean_nees <= 3.0 and 0.3 <= report.online_nees <= 3.0
    assert report.graph_rmse_m < report.dead_reckoning_rmse_m
    assert report.graph_ate_m < 0.75 * report.dead_reckoning_ate_m
