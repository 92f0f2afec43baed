"""Drawings of recordings (matplotlib, no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402
from matplotlib.patches import Wedge  # noqa: E402

from vmnav.shared.analysis import RunData  # noqa: E402
from vmnav.shared.world import World  # noqa: E402


def draw_world(ax: plt.Axes, world: World) -> None:
    for shape in world.shapes():
        ax.add_patch(PolygonPatch(np.asarray(shape.exterior.coords), closed=True, color="0.25",
                                  zorder=3))
    x0, y0, x1, y1 = world.bounds_m
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.plot(world.start.x_m, world.start.y_m, "*", color="tab:blue", ms=14, zorder=6,
            label="start")
    for i, (gx, gy) in enumerate(world.goals, start=1):
        ax.plot(gx, gy, "x", color="tab:red", ms=10, mew=2.5, zorder=6)
        ax.annotate(str(i), (gx, gy), textcoords="offset points", xytext=(6, 6), color="tab:red",
                    weight="bold")


def plot_run(run: RunData, world: World, out: Path, sonar_every: int = 5) -> Path:
    """Structures, sonar coverage, the true path and the estimated path when there is one."""
    sonar = run.config.sim.sonar if run.config else None
    fig, ax = plt.subplots(figsize=(11, 11 * world.size_m[1] / world.size_m[0] + 1))
    if sonar is not None:
        for x, y, yaw in run.sonar_poses[::sonar_every]:
            ax.add_patch(Wedge((x, y), sonar.range_max_m, np.degrees(yaw) + sonar.aperture_min_deg,
                               np.degrees(yaw) + sonar.aperture_max_deg, color="tab:cyan",
                               alpha=0.03, lw=0, zorder=1))
    draw_world(ax, world)
    ax.plot(run.truth.xy[:, 0], run.truth.xy[:, 1], color="tab:green", lw=1.6, zorder=5,
            label=f"true path ({run.truth.length_m:.0f} m)")
    if run.estimate is not None:
        ax.plot(run.estimate.xy[:, 0], run.estimate.xy[:, 1], color="tab:orange", lw=1.2,
                ls="--", zorder=5, label="estimated path")
    if run.collided:
        ax.plot(*run.truth.xy[-1], "o", color="red", ms=12, zorder=7, label="collision")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(f"{world.name}: sonar coverage (cyan), structures (grey)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_virtual_map(vmap, world: World | None, trajectory: np.ndarray, out: Path) -> Path:  # type: ignore[no-untyped-def]
    """The virtual map coloured by log det Sigma_v, with structures and the keyframe trajectory:
    the cost map a mission will plan on."""
    rows, cols = vmap.cov_xx.shape
    x0, y0 = vmap.origin_xy
    extent = (x0, x0 + cols * vmap.resolution_m, y0, y0 + rows * vmap.resolution_m)
    size = (extent[1] - extent[0], extent[3] - extent[2])
    fig, ax = plt.subplots(figsize=(11, 11 * size[1] / max(size[0], 1) + 1))
    image = ax.imshow(vmap.logdet, origin="lower", extent=extent, cmap="viridis",
                      interpolation="nearest", zorder=1)
    fig.colorbar(image, ax=ax, shrink=0.7, label="log det Sigma_v (m^4)")
    if world is not None:
        draw_world(ax, world)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    if len(trajectory):
        ax.plot(trajectory[:, 0], trajectory[:, 1], color="white", lw=1.0, zorder=5,
                label="keyframes (SLAM)")
        ax.legend(loc="upper left", fontsize=8)
    ax.set_title("virtual map: log det of each cell's covariance (dark: well localised)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _ellipse_points(mean: np.ndarray, cov: np.ndarray, scale: float) -> np.ndarray:
    vals, vecs = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 48)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (mean[:, None] + vecs @ (np.sqrt(np.maximum(vals, 0))[:, None] * scale * circle)).T


def plot_mission(vmap, world: World, trace, candidates, title: str, out: Path,  # type: ignore[no-untyped-def]
                 ellipse_every_m: float = 15.0) -> Path:
    """The paper's Fig. 1 (bottom): the virtual map by log det, structures, start and goal, the
    true and estimated paths, 95 % confidence ellipses along the estimate, and the candidate
    actions of one replan."""
    fig, ax = plt.subplots(figsize=(11, 11 * world.size_m[1] / world.size_m[0] + 1))
    if vmap is not None:
        rows, cols = vmap.cov_xx.shape
        x0, y0 = vmap.origin_xy
        extent = (x0, x0 + cols * vmap.resolution_m, y0, y0 + rows * vmap.resolution_m)
        image = ax.imshow(vmap.logdet, origin="lower", extent=extent, cmap="viridis",
                          interpolation="nearest", zorder=1)
        fig.colorbar(image, ax=ax, shrink=0.7, label="log det Sigma_v (m^4)")
    draw_world(ax, world)
    ax.plot(trace.truth[:, 0], trace.truth[:, 1], color="white", lw=1.8, zorder=5,
            label="true path")
    ax.plot(trace.estimate[:, 0], trace.estimate[:, 1], color="tab:orange", lw=1.2, ls="--",
            zorder=5, label="estimated path")
    scale = np.sqrt(5.991)  # chi2(0.95, 2): the 95 % ellipse
    next_at = 0.0
    for d, mean, cov in zip(trace.distance_m, trace.estimate, trace.covariance, strict=True):
        if d >= next_at:
            pts = _ellipse_points(mean[:2], cov[:2, :2], scale)
            ax.plot(pts[:, 0], pts[:, 1], color="tab:pink", lw=0.9, zorder=6)
            next_at = d + ellipse_every_m
    if candidates is not None:
        for i, c in enumerate(candidates.candidates):
            chosen = i == candidates.chosen
            path = np.asarray(c.path)
            ax.plot(path[:, 0], path[:, 1], lw=2.2 if chosen else 0.8, zorder=4,
                    color="tab:green" if chosen else "0.85", alpha=1.0 if chosen else 0.7)
            x, y = c.waypoint
            if c.kind == "pr":
                ax.annotate("", (x + 4 * np.cos(c.heading_rad), y + 4 * np.sin(c.heading_rad)),
                            (x, y), arrowprops={"arrowstyle": "->", "color": "magenta", "lw": 2},
                            zorder=7)
            else:
                ax.plot(x, y, "D", color="lime", ms=8, zorder=7)
        ax.plot([], [], color="tab:green", lw=2.2,
                label=f"chosen candidate of replan {candidates.replan}")
        ax.plot([], [], "D", color="lime", label="shortest-distance action")
        ax.plot([], [], color="magenta", lw=2, label="place-revisiting actions")
    ax.plot([], [], color="tab:pink", label="95 % confidence ellipses")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
