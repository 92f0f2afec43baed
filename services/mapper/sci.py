"""Split covariance intersection (Julier & Uhlmann, "General decentralized data fusion with
covariance intersection", 2001; Li et al., "Split covariance intersection filter", 2013), as the
virtual map of Wang & Englot fuses repeated observations of a cell.

Each estimate is split into a part that may be correlated with the other's (here: what comes from
the pose uncertainty of the keyframes, Sigma_d) and a part known to be independent (the sonar
noise, Sigma_i). With a weight w in [0, 1]:

    P1 = Sigma_1d / w + Sigma_1i,   P2 = Sigma_2d / (1 - w) + Sigma_2i,   P = (P1^-1 + P2^-1)^-1
    Sigma_i' = P (P1^-1 Sigma_1i P1^-1 + P2^-1 Sigma_2i P2^-1) P,   Sigma_d' = P - Sigma_i'

and w is chosen to minimise det P (w = 1 gives estimate 1 unchanged, w = 0 estimate 2, so the
result is never worse than the better input). Everything here works on arrays of 2x2 matrices
stored as (..., 3) = (xx, xy, yy), vectorised over cells.
"""

from __future__ import annotations

import numpy as np

WEIGHTS = np.linspace(0.0, 1.0, 21)  # w = 0 and w = 1 included: never worse than either input


def det(m: np.ndarray) -> np.ndarray:
    return m[..., 0] * m[..., 2] - m[..., 1] ** 2


def inv(m: np.ndarray) -> np.ndarray:
    d = det(m)[..., None]
    return np.stack([m[..., 2], -m[..., 1], m[..., 0]], axis=-1) / d


def sandwich(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a b a^T for symmetric 2x2 a and b, symmetric result."""
    a11, a12, a22 = a[..., 0], a[..., 1], a[..., 2]
    b11, b12, b22 = b[..., 0], b[..., 1], b[..., 2]
    # (a b) then (a b) a
    c11, c12 = a11 * b11 + a12 * b12, a11 * b12 + a12 * b22
    c21, c22 = a12 * b11 + a22 * b12, a12 * b12 + a22 * b22
    return np.stack([c11 * a11 + c12 * a12, c11 * a12 + c12 * a22, c21 * a12 + c22 * a22], -1)


def split_ci(d1: np.ndarray, i1: np.ndarray, d2: np.ndarray, i2: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Fuse (d1, i1) with (d2, i2), arrays (N, 3). Returns the fused (d, i). All weights are
    tried at once, an array (W, N, 3); w = 0 and w = 1 are the inputs themselves."""
    w = WEIGHTS[1:-1, None, None]
    eye = 1e-12 * np.array([1.0, 0.0, 1.0])
    q1 = inv(d1[None] / w + i1[None] + eye)
    q2 = inv(d2[None] / (1.0 - w) + i2[None] + eye)
    p = inv(q1 + q2)
    inew = sandwich(p, sandwich(q1, np.broadcast_to(i1, q1.shape))
                    + sandwich(q2, np.broadcast_to(i2, q2.shape)))
    p_all = np.concatenate([(d2 + i2)[None], p, (d1 + i1)[None]])
    i_all = np.concatenate([i2[None], inew, i1[None]])
    best = np.argmin(det(p_all), axis=0)  # ties: the first, w = 0 (an input unchanged)
    n = np.arange(d1.shape[0])
    fused, indep = p_all[best, n], i_all[best, n]
    return fused - indep, indep
