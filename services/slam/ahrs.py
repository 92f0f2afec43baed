"""The AHRS heading as factors of the pose graph, its bias a variable of the graph
(`slam.ahrs_bias_factors`; off by default: the paper's model has no absolute heading).

The AHRS measures z = yaw + b + v: v white (`sim.imu.sigma_yaw_rad` per sample), b a
first-order Gauss-Markov bias (`heading_bias_sigma_rad`, `heading_bias_tau_s`), the spec dead
reckoning's filter also uses (services/slam/ekf.py). Taken as independent per keyframe, as the
`heading_sigma_rad` option takes it, the slow bias makes the graph sure of a heading that is
off (README, "The uncertainty model"). Here the bias is what it is, one variable B(k) per
keyframe:

  "ahrs"  keys (k,):   theta_k + b_k = z_k,  sigma_v / sqrt(n)  (z: the n samples since the
                       previous keyframe, each carried to the keyframe by the gyro)
  "bias"  keys (k,):   b_k = 0,  sigma_b  (the first keyframe of a run: the bias's stationary
                       spread)
  "bias"  keys (j, k): b_k = phi b_j,  sigma_b sqrt(1 - phi^2),  phi = exp(-dt / tau)

so the graph knows the heading to the bias's spread, and better only where the bias's
correlation and the loops say so. Over a run several times tau long, averaging the bias out
still gives a heading prior, where the paper's graph's heading random-walks away from its one
anchor between loops. The white noise that the odometry factors' heading also carries (dead
reckoning fuses the same AHRS) is counted twice; the odometry's heading sigma is twice dead
reckoning's error per keyframe, which covers it.

In a `Factor` message the 1-D kinds keep their variance at `covariance[0]` (the rest 0), and
the GM factor's phi at `measurement[0]`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from vmnav.shared.config import ImuConfig
from vmnav.shared.messages import Factor

X = gtsam.symbol_shorthand.X
B = gtsam.symbol_shorthand.B
KINDS = ("ahrs", "bias")


@dataclass(frozen=True)
class AhrsParams:
    sigma_rad: float  # white noise per sample
    bias_sigma_rad: float  # the bias's stationary sigma
    bias_tau_s: float  # its correlation time

    @classmethod
    def from_imu(cls, imu: ImuConfig) -> AhrsParams:
        return cls(imu.sigma_yaw_rad, imu.heading_bias_sigma_rad, imu.heading_bias_tau_s)


class AhrsAverage:
    """The AHRS samples since the last keyframe, each carried to the keyframe's time by the
    gyro (sample and hold, as dead reckoning integrates it), averaged."""

    def __init__(self) -> None:
        self._gyro = 0.0  # the gyro's heading integral, unwrapped, at the last sample
        self._t_ns: int | None = None
        self._rate = 0.0
        self._ref = 0.0  # the first residual since the last keyframe: the others unwrap by it
        self._sum = 0.0
        self.n = 0

    def on_imu(self, stamp_ns: int, yaw_rad: float, yaw_rate_radps: float) -> None:
        if self._t_ns is not None:
            self._gyro += self._rate * (stamp_ns - self._t_ns) * 1e-9
        self._t_ns, self._rate = stamp_ns, yaw_rate_radps
        residual = yaw_rad - self._gyro  # the AHRS less the gyro's integral: the offset
        if self.n == 0:
            self._ref = math.remainder(residual, math.tau)
        self._sum += math.remainder(residual - self._ref, math.tau)
        self.n += 1

    def take(self, stamp_ns: int) -> tuple[float, int] | None:
        """(the averaged heading at `stamp_ns`, how many samples) and start again; None
        without a sample since the last call."""
        if self.n == 0 or self._t_ns is None:
            return None
        gyro = self._gyro + self._rate * (stamp_ns - self._t_ns) * 1e-9
        z = math.remainder(gyro + self._ref + self._sum / self.n, math.tau)
        n, self.n, self._sum = self.n, 0, 0.0
        return z, n


def factors(params: AhrsParams, key: int, stamp_ns: int, previous: tuple[int, int] | None,
            heading: tuple[float, int] | None) -> list[Factor]:
    """Keyframe `key`'s factors: its bias's prior (`previous` None: the first keyframe of the
    run) or Gauss-Markov link from the previous keyframe (key, stamp), and its AHRS heading
    (z, samples) when it has one."""
    out = []
    if previous is None:
        out.append(_factor("bias", (key,), 0.0, params.bias_sigma_rad**2))
    else:
        dt = max((stamp_ns - previous[1]) * 1e-9, 0.0)
        phi = math.exp(-dt / params.bias_tau_s)
        # a floor keeps two keyframes of the same stamp from a singular factor
        out.append(_factor("bias", (previous[0], key), phi,
                           max(params.bias_sigma_rad**2 * (1.0 - phi * phi), 1e-12)))
    if heading is not None:
        z, n = heading
        out.append(_factor("ahrs", (key,), z, params.sigma_rad**2 / n))
    return out


def _factor(kind: str, keys: tuple[int, ...], value: float, variance: float) -> Factor:
    cov = np.zeros(9)
    cov[0] = variance
    return Factor(kind=kind, keys=keys, measurement=(value, 0.0, 0.0),
                  covariance=tuple(float(c) for c in cov))


def bias_keys(factors_: list[Factor] | tuple[Factor, ...]) -> list[int]:
    """The keyframes whose bias is a variable of a graph with these factors, in order."""
    return sorted({k for f in factors_ if f.kind in KINDS for k in f.keys})


def to_gtsam(f: Factor) -> gtsam.NonlinearFactor:
    """The GTSAM factor of an "ahrs" or "bias" Factor. Both are linear in the heading's and the
    bias's local coordinates (a Pose2's heading moves by exactly its tangent's third
    component), so they are linear factors held at a linearisation point, exact at every
    other: GTSAM's own C++ factors, which iSAM2 relinearises as fast as the pose factors (a
    Python CustomFactor made each keyframe's update about 10x slower, since absolute heading
    moves every pose and iSAM2 relinearises them all)."""
    model = gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(f.covariance[0]))
    value = f.measurement[0]
    lin = gtsam.Values()
    if f.kind == "ahrs":
        k = f.keys[0]
        lin.insert(X(k), gtsam.Pose2(0.0, 0.0, value))  # at theta = z, b = 0 the error is 0
        lin.insert(B(k), 0.0)
        linear = gtsam.JacobianFactor(X(k), _D_HEADING, B(k), _ONE, _ZERO, model)
    elif len(f.keys) == 1:
        return gtsam.PriorFactorDouble(B(f.keys[0]), 0.0, model)
    else:
        j, k = f.keys
        lin.insert(B(j), 0.0)
        lin.insert(B(k), 0.0)
        linear = gtsam.JacobianFactor(B(j), np.array([[-value]]), B(k), _ONE, _ZERO, model)
    return gtsam.LinearContainerFactor(linear, lin)


_D_HEADING = np.array([[0.0, 0.0, 1.0]])  # d theta / d (Pose2 tangent)
_ONE = np.array([[1.0]])
_ZERO = np.array([0.0])
