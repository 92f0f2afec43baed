"""Scan registration of 2-D sonar point sets.

* `icp`: point-to-line ICP in SE(2) from an initial guess.
* `sampled_search`: global initialisation by consensus-set maximisation over a grid of poses
  around the guess: the pose whose transformed source has the most points within `inlier_m` of
  the target wins (a distance transform of the rasterised target makes each count a lookup).
* `rival_ratio`: how distinct a match is (the best shifted alternative's score over its own).
* `same_side_share`: whether both sensors see the matched surfaces from the same side.
* `constrained_directions`: the translation directions a match fixes (a straight wall: only the
  one across it); `strongest_direction`: the one it fixes best.
* `restarts_agree` / `restart_checks` / `restart_ends`: the repeatability test of a match (ICP
  from several starts ends in one place, measured along the fixed directions);
  `heading_restart_checks`: the same from the match turned either way, on the points alone.
* `match_covariance`: the covariance of an aligned match from the point-to-line Hessian,
  Sigma = s^2 (sum J_i^T J_i)^-1 with J_i = n_i^T [I, R'(th) p_i] and s^2 the mean residual.

Poses are (x, y, theta) of the source frame in the target frame: p_t = R(theta) p_s + (x, y).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vmnav.shared.distance import edt
from vmnav.shared.geometry import wrap_angles


@dataclass(frozen=True)
class Match:
    pose: tuple[float, float, float]
    fitness: float  # fraction of source points with a target point within the distance
    rmse_m: float
    inliers: int


def transform(points: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return points @ np.array([[c, s], [-s, c]]) + np.array(pose[:2])


def score(source: np.ndarray, target: np.ndarray, pose: tuple[float, float, float],
          max_distance_m: float, tree: cKDTree | None = None) -> Match:
    """The match at `pose`: the share of source points within `max_distance_m` of the target,
    and their RMS distance (`tree`: the target's cKDTree, when the caller has one)."""
    if len(source) == 0 or len(target) == 0:
        return Match(pose, 0.0, math.inf, 0)
    tree = cKDTree(target) if tree is None else tree
    d, _ = tree.query(transform(source, pose), distance_upper_bound=max_distance_m)
    ok = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else math.inf
    return Match(pose, float(ok.mean()), rmse, int(ok.sum()))


def line_normals(points: np.ndarray, k: int = 6) -> np.ndarray:
    """Unit normal of each point's neighbourhood (the direction of least spread, by PCA)."""
    if len(points) < 3:
        return np.tile([1.0, 0.0], (len(points), 1))
    _, idx = cKDTree(points).query(points, k=min(k, len(points)))
    nbrs = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nbrs, nbrs)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]  # eigenvector of the smallest eigenvalue


def _point_to_line(source: np.ndarray, target: np.ndarray, normals: np.ndarray, tree: cKDTree,
                   pose: tuple[float, float, float],
                   max_distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Residuals r_i = n_i . (R p_i + t - q_i) of the source points with a target point within
    `max_distance_m` at `pose`, and their Jacobians J_i = n_i^T [I, R'(th) p_i] (rows of J)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    moved = transform(source, pose)
    d, j = tree.query(moved, distance_upper_bound=max_distance_m)
    ok = np.isfinite(d)
    n = normals[j[ok]]
    r = np.einsum("ni,ni->n", n, moved[ok] - target[j[ok]])
    p = source[ok]
    dr = np.column_stack([-s * p[:, 0] - c * p[:, 1], c * p[:, 0] - s * p[:, 1]])
    return r, np.column_stack([n, np.einsum("ni,ni->n", n, dr)])


def icp(source: np.ndarray, target: np.ndarray, guess: tuple[float, float, float],
        max_distance_m: float, iterations: int = 30, huber_m: float = 0.3,
        heading_prior: tuple[float, float] | None = None, normal_k: int = 6,
        normals: np.ndarray | None = None, tree: cKDTree | None = None) -> Match:
    """Point-to-line ICP in SE(2) (Censi, "An ICP variant using a point-to-line metric", ICRA
    2008), Gauss-Newton with Huber weights. Point-to-line lets a scan slide along a wall, where
    point-to-point ICP is pulled toward zero motion by the ends of the wall that the sonar's
    aperture cuts; the sliding shows in `match_covariance` instead of biasing the pose.

    `heading_prior` = (theta, weight) adds weight * (pose theta - theta)^2 to the cost (weight in
    m^2 / rad^2 of point-to-line residual): the maximum a posteriori match when the relative
    heading is known from a compass. It settles what the points leave free: a scan of an arc
    can rotate about the arc's centre while staying on it, but not against a known heading.
    `normals` (of `target`, from `line_normals`) and `tree` (its cKDTree) save recomputing them
    for several starts."""
    if len(source) < 3 or len(target) < 3:
        return Match(guess, 0.0, math.inf, 0)
    tree = cKDTree(target) if tree is None else tree
    if normals is None:
        normals = line_normals(target, normal_k)
    pose = np.array(guess, dtype=float)
    for _ in range(iterations):
        r, J = _point_to_line(source, target, normals, tree, tuple(pose), max_distance_m)
        if len(r) < 3:
            break
        w = np.where(np.abs(r) <= huber_m, 1.0, huber_m / np.maximum(np.abs(r), 1e-12))
        H = J.T @ (J * w[:, None]) + 1e-6 * np.eye(3)
        g = J.T @ (w * r)
        if heading_prior is not None:
            H[2, 2] += heading_prior[1]
            g[2] += heading_prior[1] * math.remainder(pose[2] - heading_prior[0], math.tau)
        step = -np.linalg.solve(H, g)
        pose += step
        if np.hypot(step[0], step[1]) < 1e-4 and abs(step[2]) < 1e-5:
            break
    pose[2] = math.atan2(math.sin(pose[2]), math.cos(pose[2]))
    return score(source, target, tuple(float(v) for v in pose), max_distance_m, tree)


def _near_target(target: np.ndarray, reach_m: float,
                 inlier_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A raster (cell inlier_m / 2) of where a point lies within `inlier_m` of the target. It
    reaches 35 m beyond `reach_m` on every side, so its border cells are all far from it."""
    cell = inlier_m / 2
    lo = target.min(axis=0) - reach_m - 35.0
    hi = target.max(axis=0) + reach_m + 35.0
    shape = np.ceil((hi - lo) / cell).astype(int) + 1
    occupied = np.ones(shape, dtype=bool)
    idx = np.floor((target - lo) / cell).astype(int)
    occupied[idx[:, 0], idx[:, 1]] = False
    return edt(occupied) * cell <= inlier_m, lo, cell


def _counts(source: np.ndarray, near: np.ndarray, lo: np.ndarray, cell: float,
            pose: tuple[float, float, float], offsets: np.ndarray) -> np.ndarray:
    """Source points near the target for every (dx, dy) in offsets x offsets around `pose`:
    a (n_dx, n_dy) count. A point's raster column depends on dx alone and its row on dy alone,
    so the cells are found per axis (n_offsets x n_points each) and only the lookup is done per
    (dx, dy, point); a point off the raster is clipped onto its border, which is far from the
    target (`_near_target`)."""
    base = transform(source, pose)
    cx = np.floor((base[None, :, 0] + offsets[:, None] - lo[0]) / cell)
    cy = np.floor((base[None, :, 1] + offsets[:, None] - lo[1]) / cell)
    ix = np.clip(cx, 0, near.shape[0] - 1).astype(np.intp)  # (n_dx, n_points)
    iy = np.clip(cy, 0, near.shape[1] - 1).astype(np.intp)  # (n_dy, n_points)
    # flat cell index of every (dx, dy, point): row offset per dx plus column per dy
    flat = (ix * near.shape[1])[:, None, :] + iy[None, :, :]
    return near.ravel()[flat].sum(axis=2, dtype=np.int32).astype(np.int64)


def thin(points: np.ndarray, max_points: int) -> np.ndarray:
    """Every k-th point, at most `max_points`."""
    return points[:: math.ceil(len(points) / max_points)] if len(points) > max_points else points


def sampled_search(source: np.ndarray, target: np.ndarray, guess: tuple[float, float, float],
                   half_m: float, step_m: float, half_rad: float, step_rad: float,
                   inlier_m: float, max_points: int = 300) -> tuple[tuple[float, float, float],
                                                                    int]:
    """The pose on the grid around `guess` that puts the most source points near the target.

    Scoring uses at most `max_points` of the source (every k-th point): the search only has to
    land in ICP's basin, and ICP refines with them all."""
    source = thin(source, max_points)
    near, lo, cell = _near_target(target, half_m, inlier_m)
    offsets = np.arange(-half_m, half_m + 1e-9, step_m)
    best, best_count = guess, -1
    for dth in np.arange(-half_rad, half_rad + 1e-9, step_rad):
        th = guess[2] + dth
        counts = _counts(source, near, lo, cell, (guess[0], guess[1], th), offsets)
        i, j = np.unravel_index(int(np.argmax(counts)), counts.shape)
        if counts[i, j] > best_count:
            best, best_count = (guess[0] + offsets[i], guess[1] + offsets[j], th), int(counts[i, j])
    return best, best_count


@dataclass(frozen=True)
class Seen:
    """Where a submap's sonar looked: fans of `range_m` and +-`half_aperture_rad` from each of
    `poses` (x, y, heading in the submap's frame)."""

    poses: np.ndarray
    range_m: float
    half_aperture_rad: float
    min_overlap: float = 0.5

    def raster(self, shape: tuple[int, ...], lo: np.ndarray, cell: float) -> np.ndarray:
        """The cells (centres) of a raster of `shape` from `lo` that some fan covers."""
        xs = lo[0] + (np.arange(shape[0]) + 0.5) * cell
        ys = lo[1] + (np.arange(shape[1]) + 0.5) * cell
        out = np.zeros(shape, dtype=bool)
        for x, y, th in np.asarray(self.poses, dtype=float).reshape(-1, 3):
            i0, i1 = np.searchsorted(xs, [x - self.range_m, x + self.range_m])
            j0, j1 = np.searchsorted(ys, [y - self.range_m, y + self.range_m])
            dx = xs[i0:i1, None] - x
            dy = ys[None, j0:j1] - y
            r = np.hypot(dx, dy)
            bearing = np.abs(wrap_angles(np.arctan2(dy, dx) - th))
            out[i0:i1, j0:j1] |= (r <= self.range_m) & (bearing <= self.half_aperture_rad)
        return out


def rival_ratio(source: np.ndarray, target: np.ndarray, pose: tuple[float, float, float],
                half_m: float, step_m: float, inlier_m: float, exclude_m: float,
                max_points: int = 300, directions: np.ndarray | None = None,
                seen: Seen | None = None) -> float:
    """How well the best shift of at least `exclude_m` (within `half_m`) scores against the
    match itself: source points within `inlier_m` of the target there over here. Near 1 where
    the structure repeats (a trestle's piles every 10 m, a row of slip piles): the match is one
    of several equally good ones, and only the prior picks between them.

    `directions` (unit rows, from `constrained_directions`): a shift counts as a rival only by
    its part along them. Along a straight wall every slide fits as well, but the match does not
    claim to measure that slide, so it is no rival.

    `seen` (the target keyframes' sonar fans): a shift is scored only on the source points it
    lays where the target's sonar looked, as a share of them, against the match's own share. A
    point laid beyond the target's view is no evidence against the shift: without `seen`, a
    trestle's bents one period off score 0.85 of the match where the period-shifted source
    hangs off the end of the target's view, and pass for unique. A shift that keeps less than
    `seen.min_overlap` of the source in view is no rival (too little to judge)."""
    source = thin(source, max_points)
    near, lo, cell = _near_target(target, half_m, inlier_m)
    offsets = np.arange(-half_m, half_m + 1e-9, step_m)
    offsets = offsets - offsets[np.argmin(np.abs(offsets))]  # the grid passes through pose
    counts = _counts(source, near, lo, cell, pose, offsets)
    zero = np.argmin(np.abs(offsets))
    shift = np.stack(np.broadcast_arrays(offsets[:, None], offsets[None, :]), axis=-1)
    if directions is not None:
        shift = shift @ np.asarray(directions).T
    far = np.linalg.norm(shift, axis=-1) >= exclude_m
    if seen is None:
        here = counts[zero, zero]
        return float(counts[far].max()) / max(int(here), 1) if far.any() else 0.0
    inside = _counts(source, seen.raster(near.shape, lo, cell), lo, cell, pose, offsets)
    share = counts / np.maximum(inside, 1)
    far &= inside >= seen.min_overlap * len(source)
    here = share[zero, zero]
    return float(share[far].max()) / max(float(here), 1e-9) if far.any() else 0.0


def same_side_share(source: np.ndarray, target: np.ndarray, pose: tuple[float, float, float],
                    max_distance_m: float, normals: np.ndarray, tree: cKDTree,
                    target_origin: tuple[float, float] = (0.0, 0.0)) -> float:
    """The share of matched points whose surface both sensors see from the same side: the
    target's sensor at `target_origin`, the source's at the origin of its frame (`pose` in the
    target frame). A sonar sees a face only from the water in front of it, so a match that lays
    one face of a pier on the other (sensors on either side of it) is wrong however well it
    fits: the points agree, their viewpoints cannot."""
    moved = transform(source, pose)
    d, j = tree.query(moved, distance_upper_bound=max_distance_m)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0
    q, n = target[j[ok]], normals[j[ok]]
    side_t = np.einsum("ni,ni->n", n, q - np.asarray(target_origin))
    side_s = np.einsum("ni,ni->n", n, q - np.asarray(pose[:2]))
    return float(np.mean(side_t * side_s > 0))


def constrained_directions(source: np.ndarray, target: np.ndarray,
                           pose: tuple[float, float, float], max_distance_m: float,
                           normals: np.ndarray, tree: cKDTree, degenerate_ratio: float,
                           heading_weight: float = 0.0) -> np.ndarray:
    """The translation directions (unit rows, target frame) that an aligned match fixes.

    From the point-to-line information H = J^T J at the match, with the heading prior's weight
    on the heading and the heading marginalised out (Schur complement): when the weaker
    direction carries less than `degenerate_ratio` of the stronger one's information (a
    straight wall: the slide along it costs nothing), only the stronger direction is fixed;
    else both are (the identity)."""
    info = _translation_information(source, target, pose, max_distance_m, normals, tree,
                                    heading_weight)
    if info is None:
        return np.eye(2)
    vals, vecs = info
    if vals[0] >= degenerate_ratio * max(vals[1], 1e-12):
        return np.eye(2)
    return vecs[:, 1][None, :]


def strongest_direction(source: np.ndarray, target: np.ndarray,
                        pose: tuple[float, float, float], max_distance_m: float,
                        normals: np.ndarray, tree: cKDTree, heading_weight: float = 0.0
                        ) -> np.ndarray:
    """The translation direction (a unit row, target frame) that an aligned match fixes best:
    across the wall of a quay with a dock's ends along it."""
    info = _translation_information(source, target, pose, max_distance_m, normals, tree,
                                    heading_weight)
    return np.array([[1.0, 0.0]]) if info is None else info[1][:, 1][None, :]


def wall_direction(source: np.ndarray, target: np.ndarray, pose: tuple[float, float, float],
                   max_distance_m: float, normals: np.ndarray, tree: cKDTree, fixed: np.ndarray,
                   max_turn_rad: float) -> np.ndarray:
    """The direction a match of one straight wall fixes (a unit row, target frame): across the
    wall, the strongest direction of the point-to-line information on the translation alone,
    the heading held (every matched point's normal weighs the same, so a stray return cannot
    turn it). `fixed`, the same with the heading marginalised (`constrained_directions`), is
    tilted by the normals' noise where the wall is seen from far off: the Schur complement
    turns a small correlation of the normals with their lever arm into degrees, and a
    measurement kept from the estimate along the tilted free direction then moves across the
    wall by the slide along it times the tilt. Where the two differ by more than
    `max_turn_rad`, the heading is what couples them, and `fixed` stays."""
    _, J = _point_to_line(source, target, normals, tree, pose, max_distance_m)
    if len(J) < 3:
        return fixed
    _, vecs = np.linalg.eigh(J[:, :2].T @ J[:, :2])
    across = vecs[:, 1] * (1.0 if vecs[:, 1] @ fixed[0] >= 0 else -1.0)
    if across @ fixed[0] < math.cos(max_turn_rad):
        return fixed
    return across[None, :]


def _translation_information(source: np.ndarray, target: np.ndarray,
                             pose: tuple[float, float, float], max_distance_m: float,
                             normals: np.ndarray, tree: cKDTree, heading_weight: float
                             ) -> tuple[np.ndarray, np.ndarray] | None:
    """Eigenvalues (ascending) and eigenvectors of the point-to-line information on the
    translation, the heading marginalised out (Schur complement), or None without points."""
    r, J = _point_to_line(source, target, normals, tree, pose, max_distance_m)
    if len(r) < 3:
        return None
    H = J.T @ J
    H[2, 2] += heading_weight
    Htt = H[:2, :2] - np.outer(H[:2, 2], H[2, :2]) / max(H[2, 2], 1e-12)
    return np.linalg.eigh(Htt)


def restarts_agree(align: Callable[[tuple[float, float, float]], Match],
                   pose: tuple[float, float, float], distance_m: float,
                   max_spread_m: float, directions: np.ndarray | None = None) -> bool:
    """Whether `align` (a registration from a start pose) comes back to `pose` from starts
    `distance_m` away along +-x and +-y. A match of one arc of a round pen has a family of
    equally good answers, and where ICP ends in it depends on where it started: such a match
    measures nothing along that family, however well it fits. With `directions`, only the end
    poses' offsets along them count (a wall: where ICP ends along it is no test)."""
    return all(restart_checks(align, pose, distance_m, max_spread_m, directions))


def restart_checks(align: Callable[[tuple[float, float, float]], Match],
                   pose: tuple[float, float, float], distance_m: float,
                   max_spread_m: float, directions: np.ndarray | None = None
                   ) -> Iterator[bool]:
    """The repeatability test one restart at a time (a caller may pause between them)."""
    for end in restart_ends(align, pose, distance_m):
        yield returns_to(end, pose, max_spread_m, directions)


def restart_ends(align: Callable[[tuple[float, float, float]], Match],
                 pose: tuple[float, float, float], distance_m: float
                 ) -> Iterator[tuple[float, float, float]]:
    """Where `align` ends from each start of the repeatability test (`restart_poses`), one at
    a time: a caller that judges them along more than one set of directions keeps them."""
    for start in restart_poses(pose, distance_m):
        yield align(start).pose


def heading_restart_checks(source: np.ndarray, target: np.ndarray,
                           pose: tuple[float, float, float], turn_rad: float,
                           max_distance_m: float, refine_distance_m: float, max_spread_m: float,
                           directions: np.ndarray | None, normals: np.ndarray, tree: cKDTree
                           ) -> Iterator[bool]:
    """The repeatability test in heading, on the points alone: from `pose` turned by
    +-`turn_rad`, ICP with no heading prior must come back within `max_spread_m` of `pose`
    (along `directions` only). Structure seen from far off fixes heading and offset only
    together: turned, the match slides along a valley of equally good fits, and a heading prior
    (the IMU's, biased by a few degrees between visits) is what picks where it ends. One check
    at a time, as `restart_checks`."""
    x, y, th = pose
    for turn in (turn_rad, -turn_rad):
        m = icp(source, target, (x, y, th + turn), max_distance_m, normals=normals, tree=tree)
        m = icp(source, target, m.pose, refine_distance_m, normals=normals, tree=tree)
        yield returns_to(m.pose, pose, max_spread_m, directions)


def restart_poses(pose: tuple[float, float, float], distance_m: float
                  ) -> list[tuple[float, float, float]]:
    """The starts of the repeatability test: `pose` moved `distance_m` along +-x and +-y."""
    x, y, th = pose
    return [(x + dx, y + dy, th) for dx, dy in ((distance_m, 0.0), (-distance_m, 0.0),
                                                (0.0, distance_m), (0.0, -distance_m))]


def returns_to(other: tuple[float, float, float], pose: tuple[float, float, float],
               max_spread_m: float, directions: np.ndarray | None = None) -> bool:
    """Whether `other` lies within `max_spread_m` of `pose` (along `directions` only)."""
    d = np.array([other[0] - pose[0], other[1] - pose[1]])
    if directions is not None:
        d = np.asarray(directions) @ d
    return float(np.linalg.norm(d)) <= max_spread_m


def match_covariance(source: np.ndarray, target: np.ndarray, match: Match,
                     max_distance_m: float, floor_m: float = 0.05,
                     normal_k: int = 6, normals: np.ndarray | None = None,
                     tree: cKDTree | None = None) -> np.ndarray:
    """3x3 covariance of (x, y, theta) of an aligned match: s^2 (J^T J)^-1 of its point-to-line
    residuals at the solution, s^2 their mean square (at least floor_m^2). Along a lone wall the
    along-wall variance is large, as it should be."""
    tree = cKDTree(target) if tree is None else tree
    normals = line_normals(target, normal_k) if normals is None else normals
    r, J = _point_to_line(source, target, normals, tree, match.pose, max_distance_m)
    if len(r) < 3:
        return np.diag([1e2, 1e2, 1.0])
    sigma2 = max(float(np.mean(r**2)), floor_m**2)
    return sigma2 * np.linalg.inv(J.T @ J + 1e-9 * np.eye(3))


def factor_covariance(source: np.ndarray, target: np.ndarray, match: Match, max_distance_m: float,
                      inflation: float, floor_sigmas: tuple[float, float, float],
                      normals: np.ndarray | None = None, tree: cKDTree | None = None,
                      normal_k: int = 6) -> np.ndarray:
    """The covariance a match's factor carries (ICP and loops): its own covariance inflated
    (sonar points are not independent), plus the ICP noise as a floor (Bruce's)."""
    cov = match_covariance(source, target, match, max_distance_m, normal_k=normal_k,
                           normals=normals, tree=tree)
    return cov * inflation + np.diag(np.square(floor_sigmas))
