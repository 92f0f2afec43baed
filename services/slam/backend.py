"""The pose-graph back end: GTSAM iSAM2 over Pose2 keyframes, and the exact graph it holds as
`Factor` messages, so that a subscriber of `slam/graph` can rebuild it (`rebuild`).

GTSAM's Pose2 covariances are in the body frame of the pose (its tangent space at the estimate);
`world_covariance` rotates the position block into `map`.
"""

from __future__ import annotations

import gtsam
import numpy as np

from vmnav.services.slam import ahrs
from vmnav.shared.geometry import covariance_to_map
from vmnav.shared.messages import Factor, PoseGraph

X = gtsam.symbol_shorthand.X


def noise(covariance: np.ndarray, robust: str = "") -> gtsam.noiseModel.Base:
    gaussian = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    if not robust:
        return gaussian
    kind, _, k = robust.partition(":")
    kernels = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy,
               "huber": gtsam.noiseModel.mEstimator.Huber}
    return gtsam.noiseModel.Robust.Create(kernels[kind].Create(float(k or 1.0)), gaussian)


def to_factor(f: Factor) -> gtsam.NonlinearFactor:
    if f.kind in ahrs.KINDS:  # the AHRS heading and its bias (services/slam/ahrs.py)
        return ahrs.to_gtsam(f)
    z = gtsam.Pose2(*f.measurement)
    model = noise(np.reshape(f.covariance, (3, 3)), f.robust)
    if f.kind == "prior":
        return gtsam.PriorFactorPose2(X(f.keys[0]), z, model)
    return gtsam.BetweenFactorPose2(X(f.keys[0]), X(f.keys[1]), z, model)


def rebuild(graph: PoseGraph) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The GTSAM graph and estimate a `slam/graph` message describes."""
    g = gtsam.NonlinearFactorGraph()
    for f in graph.factors:
        g.add(to_factor(f))
    values = gtsam.Values()
    for key, pose in zip(graph.keys, graph.poses, strict=True):
        values.insert(X(key), gtsam.Pose2(*pose))
    for key in ahrs.bias_keys(graph.factors):
        # the message holds no bias estimate; the bias enters its factors linearly, so the
        # graph's information (its marginals) does not depend on where it starts
        values.insert(ahrs.B(key), 0.0)
    return g, values


def world_covariance(pose: gtsam.Pose2, body_cov: np.ndarray) -> np.ndarray:
    """Pose2 covariance from GTSAM's body frame to `map` (x, y rotated by the heading)."""
    return covariance_to_map(pose.theta(), body_cov)


class Backend:
    def __init__(self, relinearize_threshold: float = 0.01) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.factors: list[Factor] = []
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self.keys: list[int] = []
        self.estimate = gtsam.Values()

    def add_keyframe(self, key: int, initial: gtsam.Pose2) -> None:
        self._values.insert(X(key), initial)
        self.keys.append(key)

    def add_bias(self, key: int, initial: float) -> None:
        """Keyframe `key`'s AHRS bias as a variable (services/slam/ahrs.py)."""
        self._values.insert(ahrs.B(key), initial)

    def bias(self, key: int) -> float:
        return self.estimate.atDouble(ahrs.B(key))

    def add(self, factor: Factor) -> None:
        self.factors.append(factor)
        self._graph.add(to_factor(factor))

    def update(self, extra_iterations: int = 0) -> None:
        self.isam.update(self._graph, self._values)
        for _ in range(extra_iterations):
            self.isam.update()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self.estimate = self.isam.calculateEstimate()

    def pose(self, key: int) -> gtsam.Pose2:
        return self.estimate.atPose2(X(key))

    def marginal(self, key: int) -> np.ndarray:
        """Body-frame 3x3 marginal covariance of keyframe `key`."""
        return self.isam.marginalCovariance(X(key))
