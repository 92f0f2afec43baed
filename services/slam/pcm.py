"""Pairwise Consistent Measurement set maximisation (Mangelson et al., ICRA 2018) for loop
closures.

Two loops a (z_a: pose of i_a in j_a's frame) and b are consistent when the cycle they close with
the current trajectory estimate,  (x_ja^-1 x_jb) z_b (x_ib^-1 x_ia) z_a^-1,  is the identity
within chi2: e^T Sigma^-1 e <= chi2(0.99, 3) = 11.34, e = Log(cycle),
Sigma = Sigma_a + Sigma_b + the odometry uncertainty of the two trajectory segments.
The largest clique of mutually consistent loops is accepted.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np


@dataclass(frozen=True)
class LoopCandidate:
    i: int  # the new keyframe
    j: int  # the old keyframe it matched
    z: gtsam.Pose2  # pose of i in j's frame
    covariance: np.ndarray  # 3x3
    born: int  # keyframe count when proposed


def residual(a: LoopCandidate, b: LoopCandidate, est: Callable[[int], gtsam.Pose2]) -> np.ndarray:
    cycle = est(a.j).between(est(b.j)).compose(b.z).compose(est(b.i).between(est(a.i))).compose(
        a.z.inverse())
    return gtsam.Pose2.Logmap(cycle)


def consistent(a: LoopCandidate, b: LoopCandidate, est: Callable[[int], gtsam.Pose2],
               odometry_cov_per_keyframe: np.ndarray, chi2: float) -> bool:
    e = residual(a, b, est)
    steps = abs(a.j - b.j) + abs(a.i - b.i)
    cov = a.covariance + b.covariance + odometry_cov_per_keyframe * steps
    return float(e @ np.linalg.solve(cov, e)) <= chi2


def max_clique(n: int, adjacent: np.ndarray) -> list[int]:
    """The largest clique of an undirected graph (Bron-Kerbosch with pivoting; n is small).
    Ties go to the clique with the lowest indices, so the answer is deterministic."""
    best: list[int] = []

    def expand(r: list[int], p: set[int], x: set[int]) -> None:
        nonlocal best
        if not p and not x:
            if len(r) > len(best) or (len(r) == len(best) and sorted(r) < sorted(best)):
                best = sorted(r)
            return
        pivot = max(p | x, key=lambda u: (int(adjacent[u, list(p)].sum()) if p else 0, -u))
        for v in sorted(p - {u for u in p if adjacent[pivot, u]}):
            nbrs = {u for u in range(n) if adjacent[v, u] and u != v}
            expand(r + [v], p & nbrs, x & nbrs)
            p = p - {v}
            x = x | {v}

    expand([], set(range(n)), set())
    return best
