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

import numba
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


@numba.njit(cache=True, nogil=True)
def _inv(a0: float, a1: float, a2: float) -> tuple[float, float, float]:
    d = a0 * a2 - a1 * a1
    return a2 / d, -a1 / d, a0 / d


@numba.njit(cache=True, nogil=True)
def _sandwich(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float
              ) -> tuple[float, float, float]:
    c11, c12 = a0 * b0 + a1 * b1, a0 * b1 + a1 * b2
    c21, c22 = a1 * b0 + a2 * b1, a1 * b1 + a2 * b2
    return c11 * a0 + c12 * a1, c11 * a1 + c12 * a2, c21 * a1 + c22 * a2


@numba.njit(cache=True, nogil=True)
def fuse_one(dep: np.ndarray, ind: np.ndarray, observed: np.ndarray, c: int, e0: float,
             e1: float, e2: float, j0: float, j1: float, j2: float, weights: np.ndarray) -> None:
    """Observation (e: pose-correlated, j: independent part) of cell `c` into the map's (dep,
    ind, observed), in place: a cell's first observation replaces the prior, a later one is
    fused by `split_ci`, with its operations in its order, so the results are the same to the
    bit (a test holds them to it)."""
    if not observed[c]:
        dep[c, 0], dep[c, 1], dep[c, 2] = e0, e1, e2
        ind[c, 0], ind[c, 1], ind[c, 2] = j0, j1, j2
        observed[c] = True
        return
    eps = 1e-12
    d0, d1, d2 = dep[c, 0], dep[c, 1], dep[c, 2]
    h0, h1, h2 = ind[c, 0], ind[c, 1], ind[c, 2]
    # w = 0: the new observation alone, the first candidate (ties keep it)
    b0, b1, b2 = e0 + j0, e1 + j1, e2 + j2
    best = b0 * b2 - b1 * b1
    f0, f1, f2 = b0, b1, b2
    g0, g1, g2 = j0, j1, j2
    for k in range(1, len(weights) - 1):
        w = weights[k]
        q10, q11, q12 = _inv(d0 / w + h0 + eps, d1 / w + h1 + 0.0, d2 / w + h2 + eps)
        v = 1.0 - w
        q20, q21, q22 = _inv(e0 / v + j0 + eps, e1 / v + j1 + 0.0, e2 / v + j2 + eps)
        p0, p1, p2 = _inv(q10 + q20, q11 + q21, q12 + q22)
        det = p0 * p2 - p1 * p1
        if det < best:
            s10, s11, s12 = _sandwich(q10, q11, q12, h0, h1, h2)
            s20, s21, s22 = _sandwich(q20, q21, q22, j0, j1, j2)
            best = det
            f0, f1, f2 = p0, p1, p2
            g0, g1, g2 = _sandwich(p0, p1, p2, s10 + s20, s11 + s21, s12 + s22)
    # w = 1: the map's estimate unchanged
    a0, a1, a2 = d0 + h0, d1 + h1, d2 + h2
    if a0 * a2 - a1 * a1 < best:
        f0, f1, f2 = a0, a1, a2
        g0, g1, g2 = h0, h1, h2
    dep[c, 0], dep[c, 1], dep[c, 2] = f0 - g0, f1 - g1, f2 - g2
    ind[c, 0], ind[c, 1], ind[c, 2] = g0, g1, g2


@numba.njit(cache=True, nogil=True)
def fuse_into(dep: np.ndarray, ind: np.ndarray, observed: np.ndarray, cells: np.ndarray,
              d_new: np.ndarray, i_new: np.ndarray, weights: np.ndarray) -> None:
    """One keyframe's observations of distinct `cells` into the map, in place (`fuse_one`)."""
    for n in range(len(cells)):
        fuse_one(dep, ind, observed, cells[n], d_new[n, 0], d_new[n, 1], d_new[n, 2],
                 i_new[n, 0], i_new[n, 1], i_new[n, 2], weights)


@numba.njit(cache=True, nogil=True)
def fuse_keyframes(dep: np.ndarray, ind: np.ndarray, observed: np.ndarray, starts: np.ndarray,
                   cells: np.ndarray, h1a: np.ndarray, h1b: np.ndarray, i_new: np.ndarray,
                   covs_world: np.ndarray, only: np.ndarray, weights: np.ndarray) -> None:
    """Keyframe after keyframe (observations starts[k]:starts[k+1], their cells, H1's pose
    columns a = -r sin, b = r cos and independent parts), each with its world-frame pose
    covariance, fused into the cells where `only` is True: Sigma_dep = H1 Sigma_x H1^T in
    compiled code (the same product as `builder._dependent`, to rounding)."""
    for k in range(len(starts) - 1):
        C = covs_world[k]
        for n in range(starts[k], starts[k + 1]):
            c = cells[n]
            if not only[c]:
                continue
            a, b = h1a[n], h1b[n]
            t00, t01, t02 = C[0, 0] + a * C[2, 0], C[0, 1] + a * C[2, 1], C[0, 2] + a * C[2, 2]
            t11, t12 = C[1, 1] + b * C[2, 1], C[1, 2] + b * C[2, 2]
            fuse_one(dep, ind, observed, c, t00 + t02 * a, t01 + t02 * b, t11 + t12 * b,
                     i_new[n, 0], i_new[n, 1], i_new[n, 2], weights)
