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
