"""The planner's actions (paper Sec. IV-C): shortest-distance targets along the A* path to the goal,
and place-revisiting targets around clusters of occupied cells (Algorithm 1).

Algorithm 1 as printed accepts a target when its distance to the accepted ones is *at most* d_pr;
its text asks for a *minimum* separation, which is what is done here.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from vmnav.shared.geometry import arc_lengths, polyline_length, segment_lengths


@dataclass(frozen=True)
class Action:
    kind: str  # "sd", "pr" or "search" (search.py)
    xy: tuple[float, float]
    heading_rad: float  # sd: along the path; pr: facing its cluster
    along_m: float = 0.0  # sd: the target's arc length along the shortest path; pr: unused


def point_along(path: np.ndarray, distance_m: float) -> tuple[np.ndarray, float, int]:
    """(point, heading, segment index) `distance_m` along the polyline, clamped to its end."""
    path = np.asarray(path, dtype=float)
    seg = np.diff(path, axis=0)
    lengths, cum = segment_lengths(path), arc_lengths(path)
    if len(lengths) == 0:
        return path[0], 0.0, 0
    s = min(max(distance_m, 0.0), cum[-1])
    i = int(min(np.searchsorted(cum, s, side="right") - 1, len(lengths) - 1))
    f = (s - cum[i]) / lengths[i] if lengths[i] > 0 else 1.0
    return path[i] + f * seg[i], math.atan2(seg[i, 1], seg[i, 0]), i


def shortest_distance_actions(path: np.ndarray, d_sd_m: float, n_sd: int) -> list[Action]:
    """N_sd targets at d_sd, 2 d_sd, ... along the shortest path; the goal when it is nearer."""
    length = polyline_length(path)
    out: list[Action] = []
    for i in range(1, n_sd + 1):
        xy, heading, _ = point_along(path, i * d_sd_m)
        out.append(Action("sd", (float(xy[0]), float(xy[1])), heading, min(i * d_sd_m, length)))
        if i * d_sd_m >= length:
            break
    return out


def cut_at(path: np.ndarray, distance_m: float) -> np.ndarray:
    """The polyline's first `distance_m`."""
    xy, _, i = point_along(path, distance_m)
    return np.vstack([path[: i + 1], xy])


def distance_to_polyline(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point (N, 2) to the polyline (M, 2)."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(path) == 1:
        return np.hypot(*(points - path[0]).T)
    a, b = path[:-1], path[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(1), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(-1) / denom[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.hypot(*(points[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1)


def import_clustering() -> tuple[Any, Any]:
    """(KMeans, threadpool_limits), imported on first use: scikit-learn takes about a second to
    import, and only the strategies that revisit places cluster (a planner process that never
    does starts without it; one that will imports it while it is built).

    scikit-learn imports pandas when it is installed (vmnav's reports use it), for one helper
    that k-means never calls (`sklearn.utils.fixes.pd_fillna`): half of scikit-learn's import
    time here (0.19 of 0.40 s). Unless pandas is loaded already, it is hidden while scikit-learn
    loads (an `import pandas` then raises ImportError, which scikit-learn expects), and
    importable again afterwards. Only the first call, the one that loads scikit-learn, hides
    it: later calls (one per replan) leave `sys.modules` alone."""
    hide = "pandas" not in sys.modules and "sklearn" not in sys.modules
    if hide:
        sys.modules["pandas"] = None  # type: ignore[assignment] - the import system's "absent"
    try:
        from sklearn.cluster import KMeans
        from threadpoolctl import threadpool_limits
    finally:
        if hide and sys.modules.get("pandas", 0) is None:
            del sys.modules["pandas"]

    return KMeans, threadpool_limits


def cluster_centres(occupied_xy: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k-means centres of the occupied cells (one thread: faster here, and reproducible)."""
    occupied_xy = np.asarray(occupied_xy, dtype=float).reshape(-1, 2)
    k = min(k, len(occupied_xy))
    if k == 0:
        return np.zeros((0, 2))
    KMeans, threadpool_limits = import_clustering()  # noqa: N806 - a class
    with threadpool_limits(1):
        km = KMeans(n_clusters=k, n_init=1, random_state=seed).fit(occupied_xy)
    return km.cluster_centers_


def revisit_circles(centres: np.ndarray, r_pr_m: float, samples: int) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """Candidate poses on a circle of radius r_pr around each centre: (xy (N, 2), heading (N,)),
    each facing its centre."""
    theta = 2.0 * math.pi * np.arange(samples) / samples
    xy = (centres[:, None, :] + r_pr_m * np.stack([np.cos(theta), np.sin(theta)], -1)[None])
    heading = np.broadcast_to(theta + math.pi, (len(centres), samples))
    return xy.reshape(-1, 2), np.arctan2(np.sin(heading), np.cos(heading)).reshape(-1)


def place_revisiting(candidates_xy: np.ndarray, headings: np.ndarray, sd_path: np.ndarray,
                     n_pr: int, d_pr_m: float,
                     usable: Callable[[int], bool] | None = None) -> list[Action]:
    """Algorithm 1's selection: repeatedly the candidate closest to the shortest path, kept when
    at least d_pr from every one kept before (and `usable`, e.g. reachable), until N_pr are kept
    or none is left."""
    if n_pr == 0 or len(candidates_xy) == 0:
        return []
    d = distance_to_polyline(candidates_xy, sd_path)
    order = np.argsort(d, kind="stable")
    kept: list[int] = []
    for i in order:
        if all(math.hypot(*(candidates_xy[i] - candidates_xy[j])) >= d_pr_m for j in kept) and (
                usable is None or usable(int(i))):
            kept.append(int(i))
            if len(kept) == n_pr:
                break
    return [Action("pr", (float(candidates_xy[i, 0]), float(candidates_xy[i, 1])),
                   float(headings[i])) for i in kept]
