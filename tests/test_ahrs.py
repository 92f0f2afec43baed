"""The AHRS heading as factors of the graph with its bias a variable (`slam.ahrs_bias_factors`,
services/slam/ahrs.py): the heading average, the factors, what they do to the graph's heading
uncertainty, and SLAM with them in an exploration and in a mission from its prior."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from vmnav.services.planner.service import em_params
from vmnav.services.slam import ahrs
from vmnav.services.slam.backend import Backend, X, rebuild
from vmnav.shared import graph_feed
from vmnav.shared.analysis import slam_report
from vmnav.shared.config import ImuConfig, load_config
from vmnav.shared.errors import ConfigError
from vmnav.shared.messages import Factor, PoseGraph
from vmnav.shared.recording import iter_envelopes
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")
PARAMS = ahrs.AhrsParams.from_imu(ImuConfig())


def test_the_heading_average_carries_each_sample_to_the_keyframe_by_the_gyro():
    avg = ahrs.AhrsAverage()
    rate, bias, yaw0 = 0.2, 0.03, math.pi - 0.5  # turning through +-pi
    for i in range(1, 22):  # 7 Hz for 3 s
        t = i / 7.0
        avg.on_imu(int(t * 1e9), math.remainder(yaw0 + rate * t + bias, math.tau), rate)
    t_k = 3.1
    z, n = avg.take(int(t_k * 1e9))
    assert n == 21
    assert math.remainder(z - (yaw0 + rate * t_k + bias), math.tau) == pytest.approx(0, abs=1e-9)
    assert avg.take(int(3.2e9)) is None  # nothing since


def test_the_first_keyframe_has_the_bias_prior_and_the_next_its_gauss_markov_link():
    first = ahrs.factors(PARAMS, 0, 0, None, (0.1, 20))
    assert [f.kind for f in first] == ["bias", "ahrs"]
    assert first[0].keys == (0,) and first[0].covariance[0] == pytest.approx(0.026**2)
    assert first[1].measurement[0] == 0.1
    assert first[1].covariance[0] == pytest.approx(0.015**2 / 20)
    nxt = ahrs.factors(PARAMS, 1, int(3e9), (0, 0), None)
    assert [f.kind for f in nxt] == ["bias"] and nxt[0].keys == (0, 1)
    phi = math.exp(-3.0 / 900.0)
    assert nxt[0].measurement[0] == pytest.approx(phi)
    assert nxt[0].covariance[0] == pytest.approx(0.026**2 * (1 - phi**2))


def test_the_factors_are_exact_away_from_where_they_were_linearised():
    heading = ahrs.factors(PARAMS, 4, int(9e9), (3, int(6e9)), (3.1, 10))
    link, measured = (ahrs.to_gtsam(f) for f in heading)
    v = gtsam.Values()
    v.insert(X(4), gtsam.Pose2(120.0, -40.0, -3.1))  # across +-pi from z = 3.1
    v.insert(ahrs.B(4), 0.02)
    v.insert(ahrs.B(3), -0.01)
    sigma_v = PARAMS.sigma_rad / math.sqrt(10)
    expected = math.remainder(-3.1 + 0.02 - 3.1, math.tau) / sigma_v
    assert measured.error(v) == pytest.approx(0.5 * expected**2, rel=1e-9)
    phi = heading[0].measurement[0]
    expected = (0.02 - phi * -0.01) / math.sqrt(heading[0].covariance[0])
    assert link.error(v) == pytest.approx(0.5 * expected**2, rel=1e-9)


def _chain(rng: np.random.Generator, n: int, with_ahrs: bool) -> tuple[Backend, np.ndarray]:
    """A straight run of n keyframes 3 s apart, odometry in heading as noisy as vmnav's
    (0.005 rad) and, with_ahrs, the AHRS's heading with a Gauss-Markov bias drawn from its
    spec, solved in one update. Returns the backend and the true headings."""
    be, dt = Backend(), 3.0
    phi = math.exp(-dt / PARAMS.bias_tau_s)
    theta = np.cumsum(rng.normal(0, 0.01, n))
    b = PARAMS.bias_sigma_rad * rng.normal()
    odo = np.diag([0.2**2, 0.2**2, 0.005**2])
    pose = gtsam.Pose2(0, 0, theta[0])
    for k in range(n):
        stamp = int(k * dt * 1e9)
        if k == 0:
            be.add(Factor(kind="prior", keys=(0,), measurement=(0.0, 0.0, theta[0]),
                          covariance=tuple(np.diag([0.01, 0.01, 0.01**2]).ravel())))
        else:
            dth = theta[k] - theta[k - 1] + rng.normal(0, 0.005)
            pose = pose.compose(gtsam.Pose2(3.0, 0.0, dth))
            be.add(Factor(kind="odometry", keys=(k - 1, k), measurement=(3.0, 0.0, dth),
                          covariance=tuple(odo.ravel())))
            b = phi * b + PARAMS.bias_sigma_rad * math.sqrt(1 - phi**2) * rng.normal()
        be.add_keyframe(k, pose)
        if with_ahrs:
            be.add_bias(k, 0.0)
            z = theta[k] + b + rng.normal(0, PARAMS.sigma_rad / math.sqrt(20))
            for f in ahrs.factors(PARAMS, k, stamp, None if k == 0 else (k - 1, stamp - int(3e9)),
                                  (z, 20)):
                be.add(f)
    be.update(extra_iterations=2)
    return be, theta


def test_with_the_ahrs_the_heading_is_known_to_the_bias_spread_and_honestly():
    n = 400  # 20 minutes, longer than the bias's correlation time
    sq_err, sigmas = [], []
    for seed in range(8):
        be, theta = _chain(np.random.default_rng(seed), n, True)
        var = be.marginal(n - 1)[2, 2]
        sq_err.append(math.remainder(be.pose(n - 1).theta() - theta[-1], math.tau) ** 2 / var)
        sigmas.append(math.sqrt(var))
    without, _ = _chain(np.random.default_rng(0), n, False)
    # the paper's graph: the heading random-walks away from the one anchor
    assert math.sqrt(without.marginal(n - 1)[2, 2]) > 0.09
    # with the AHRS: about the bias's spread (0.026 rad), never far beyond it
    assert max(sigmas) < 1.2 * PARAMS.bias_sigma_rad
    assert 0.3 < float(np.mean(sq_err)) < 3.0  # and the heading's errors match it (1-DOF NEES)


def test_a_graph_message_with_ahrs_factors_rebuilds_the_same_marginals():
    be, _ = _chain(np.random.default_rng(3), 60, True)
    message = PoseGraph(keys=tuple(be.keys), stamps_ns=tuple(range(60)),
                        poses=tuple((p.x(), p.y(), p.theta()) for p in map(be.pose, be.keys)),
                        covariances=tuple((0.0,) * 9 for _ in be.keys),
                        factors=tuple(be.factors))
    g, values = rebuild(PoseGraph.decode(message.encode()))  # through the wire format
    assert g.size() == len(be.factors) and len(ahrs.bias_keys(be.factors)) == 60
    # the message holds no bias estimate: its graph's information is the backend's all the same
    rebuilt = gtsam.Marginals(g, values)
    own = gtsam.Marginals(be.isam.getFactorsUnsafe(), be.estimate)
    for k in (0, 30, 59):
        np.testing.assert_allclose(rebuilt.marginalCovariance(X(k)),
                                   own.marginalCovariance(X(k)), rtol=1e-6, atol=1e-12)


def test_the_em_planner_refuses_the_ahrs_factors():
    with pytest.raises(ConfigError, match="ahrs_bias_factors"):
        em_params(load_config(slam={"ahrs_bias_factors": True}))


@pytest.fixture(scope="module")
def ahrs_prior(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ahrs") / "explore.mcap"
    cfg = load_config(run={"max_sim_time_s": 90.0}, mission={"world": POOL},
                      control={"pose_source": "slam/pose"}, slam={"ahrs_bias_factors": True})
    result = launch("explore", graph("explore"), cfg, "inproc", path)
    assert result.status is not None
    return path


def _last_graph(path: Path) -> PoseGraph:
    g = None
    for env in iter_envelopes(path):
        if env.topic in graph_feed.TOPICS:
            g = graph_feed.follow(g, env)
    assert g is not None
    return g


def test_an_exploration_with_the_ahrs_factors_ties_every_keyframe_to_the_ahrs(ahrs_prior):
    g = _last_graph(ahrs_prior)
    kinds = [f.kind for f in g.factors]
    assert kinds.count("ahrs") == len(g.keys)  # one heading per keyframe: 7 Hz samples
    bias = [f for f in g.factors if f.kind == "bias"]
    assert [f.keys for f in bias if len(f.keys) == 1] == [(0,)]  # one chain, from the start
    assert len(bias) == len(g.keys)
    report = slam_report(ahrs_prior)
    assert 0.3 <= report.mean_nees <= 3.0
    assert report.graph_rmse_m < report.dead_reckoning_rmse_m


def test_a_mission_from_that_prior_starts_its_own_bias_chain(ahrs_prior, tmp_path):
    path = tmp_path / "mission.mcap"
    cfg = load_config(run={"max_sim_time_s": 200.0},
                      mission={"world": POOL, "route": "planner", "goal": 2,
                               "prior": str(ahrs_prior)},
                      planner={"strategy": "sd"}, slam={"ahrs_bias_factors": True})
    result = launch("mission", graph("mission"), cfg, "inproc", path)
    assert result.status is not None and result.status.state == "reached"
    prior_keys = len(_last_graph(ahrs_prior).keys)
    g = _last_graph(path)
    starts = [f.keys for f in g.factors if f.kind == "bias" and len(f.keys) == 1]
    assert starts == [(0,), (prior_keys,)]  # the prior's chain, then the mission's own
    # the mission's keyframes each have their heading
    assert sum(f.kind == "ahrs" and f.keys[0] >= prior_keys for f in g.factors) == \
        len(g.keys) - prior_keys


def test_a_mission_with_the_em_planner_and_the_ahrs_factors_is_refused_before_it_runs(
        ahrs_prior, tmp_path, cli):
    config = tmp_path / "ahrs.toml"
    config.write_text("[slam]\nahrs_bias_factors = true\n")
    out = tmp_path / "em.mcap"
    proc = cli("mission", POOL, "--goal", "2", "--planner", "em", "--prior", str(ahrs_prior),
               "--config", str(config), "--runner", "inproc", "--out", str(out))
    assert proc.returncode == 1 and "ahrs_bias_factors" in proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()
