"""Drawings of recordings (matplotlib, no screen needed).

One palette for every picture, so a path keeps its colour from one figure to the next: the true
path black (with a white edge, so it reads on dark and light cells alike), the SLAM estimate
orange dashed, dead reckoning purple dotted, loop closures red, structures grey. Legends sit
outside the map, so they never cover a structure.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.patheffects as pe  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from vmnav.shared.analysis import RunData, dead_reckoning  # noqa: E402
from vmnav.shared.world import World  # noqa: E402

TRUTH = "black"
ESTIMATE = "tab:orange"
DEAD_RECKONING = "tab:purple"
LOOP = "tab:red"
ELLIPSE = "tab:pink"
CHOSEN = "white"  # a broad band: it stands out on every virtual-map colour
OTHER = "0.55"
REVISIT = "magenta"
STRUCTURE = "0.3"
UNOBSERVED = "0.82"  # virtual-map cells still at the prior
_EDGE = [pe.Stroke(linewidth=3.2, foreground="white"), pe.Normal()]
_VMAP_CMAP = "viridis"  # dark: well localised, bright: poorly; unobserved cells grey


def _figure(world_size: tuple[float, float]) -> tuple[plt.Figure, plt.Axes]:
    w, h = world_size  # the map takes about 9 of the 11 inches across; the legend goes below
    fig, ax = plt.subplots(figsize=(11, 9 * h / max(w, 1.0) + 1.8), layout="constrained")
    return fig, ax


def _finish(fig: plt.Figure, ax: plt.Axes, title: str, ncols: int = 4) -> plt.Figure:
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(title)
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=ncols, fontsize=8,
                   frameon=False)
    return fig


def _save(fig: plt.Figure, out: Path) -> Path:
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def draw_world(ax: plt.Axes, world: World, filled: bool = True) -> None:
    """Structures (filled, or outlined over a map that shows its own occupied cells), the start,
    the goals; the axes span the world's bounds."""
    for k, shape in enumerate(world.shapes()):
        ax.add_patch(PolygonPatch(np.asarray(shape.exterior.coords), closed=True, zorder=3,
                                  facecolor=STRUCTURE if filled else "none",
                                  edgecolor=STRUCTURE if filled else "white", lw=0.8,
                                  label=None if k or not filled else "structures (the world "
                                  "file)"))
    if not filled:  # white outlines over the map; the legend needs a visible swatch
        ax.fill([], [], facecolor="none", edgecolor=STRUCTURE, label="structures (the world "
                "file), outlined")
    x0, y0, x1, y1 = world.bounds_m
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.plot(world.start.x_m, world.start.y_m, "*", color="tab:blue", mec="white", ms=15,
            zorder=8, label="start")
    for i, (gx, gy) in enumerate(world.goals, start=1):
        ax.plot(gx, gy, "X", color="tab:red", mec="white", ms=11, zorder=8,
                label="goals 1, 2, 3" if i == 1 else None)
        ax.annotate(str(i), (gx, gy), textcoords="offset points", xytext=(7, 7), color="tab:red",
                    weight="bold", zorder=8,
                    path_effects=[pe.withStroke(linewidth=2.5, foreground="white")])


def _path(ax: plt.Axes, xy: np.ndarray, kind: str, label: str) -> None:
    # the estimates over the truth: dashed and dotted, they leave it visible between their dashes
    style = {"truth": {"color": TRUTH, "lw": 1.6, "path_effects": _EDGE, "zorder": 5},
             "estimate": {"color": ESTIMATE, "lw": 1.4, "ls": "--", "zorder": 6.5},
             "dead_reckoning": {"color": DEAD_RECKONING, "lw": 1.8, "ls": ":", "zorder": 6},
             }[kind]
    ax.plot(xy[:, 0], xy[:, 1], label=label, **style)


def coverage_grid(poses: np.ndarray, bounds: tuple[float, float, float, float],
                  range_m: float, aperture_deg: tuple[float, float],
                  cell_m: float) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """How many sonar images saw each cell (its centre within range and aperture)."""
    x0, y0, x1, y1 = bounds
    xs = np.arange(x0 + cell_m / 2, x1, cell_m)
    ys = np.arange(y0 + cell_m / 2, y1, cell_m)
    gx, gy = np.meshgrid(xs, ys)
    count = np.zeros(gx.shape, dtype=np.int32)
    lo, hi = np.radians(aperture_deg[0]), np.radians(aperture_deg[1])
    for x, y, yaw in poses:
        dx, dy = gx - x, gy - y
        bearing = (np.arctan2(dy, dx) - yaw + np.pi) % (2 * np.pi) - np.pi
        count += (dx * dx + dy * dy <= range_m**2) & (bearing >= lo) & (bearing <= hi)
    return count, (x0, x0 + len(xs) * cell_m, y0, y0 + len(ys) * cell_m)


def plot_run(run: RunData, world: World, out: Path, graph=None) -> Path:  # type: ignore[no-untyped-def]
    """`run_figure`, saved to `out`."""
    return _save(run_figure(run, world, graph), out)


def run_figure(run: RunData, world: World, graph=None) -> plt.Figure:  # type: ignore[no-untyped-def]
    """Sonar coverage on a scale, structures, the true path, the dead-reckoning path (what
    `vmnav drive` reports on), and, for a SLAM run, the estimate and the loop closures of its
    last graph (`graph`: a PoseGraph)."""
    sonar = run.config.sim.sonar if run.config else None
    fig, ax = _figure(world.size_m)
    if sonar is not None and len(run.sonar_poses):
        cell = max(1.0, max(world.size_m) / 200.0)
        count, extent = coverage_grid(run.sonar_poses, world.bounds_m, sonar.range_max_m,
                                      (sonar.aperture_min_deg, sonar.aperture_max_deg), cell)
        image = ax.imshow(np.ma.masked_equal(count, 0), origin="lower", extent=extent,
                          cmap="Blues", vmin=0, interpolation="nearest", zorder=1)
        fig.colorbar(image, ax=ax, shrink=0.7,
                     label=f"sonar images that saw the cell ({cell:g} m cells; white: none)")
    draw_world(ax, world)
    _path(ax, run.truth.xy, "truth", f"true path ({run.truth.length_m:.0f} m)")
    if len(run.dvl) > 1 and len(run.imu) and len(run.truth.xy):
        dr = dead_reckoning(run.dvl, run.imu, run.truth.xy[0])
        _path(ax, dr, "dead_reckoning", "dead reckoning (DVL + IMU, from the true start)")
    if run.estimate is not None:
        _path(ax, run.estimate.xy, "estimate", "SLAM estimate (slam/pose)")
    if graph is not None:
        where = {k: p for k, p in zip(graph.keys, graph.poses, strict=True)}
        kf = np.asarray(graph.poses, dtype=float).reshape(-1, 3)
        ax.plot(kf[:, 0], kf[:, 1], "o", color=ESTIMATE, mec="black", mew=0.4, ms=3.5,
                ls="none", zorder=6.6, label=f"SLAM keyframes ({len(kf)}"
                + (", with the prior's)" if run.config and run.config.mission.prior else ")"))
        loops = [f for f in graph.factors if f.kind == "loop"]
        for n, f in enumerate(loops):
            a, b = where[f.keys[0]], where[f.keys[1]]
            ax.plot([a[0], b[0]], [a[1], b[1]], color=LOOP, lw=1.8, marker="o", ms=4,
                    zorder=7, label=f"loop closures ({len(loops)}, between keyframes)"
                    if n == 0 else None)
        if not loops:
            ax.plot([], [], color=LOOP, lw=1.8, label="loop closures: none accepted")
    if run.collided:
        ax.plot(*run.truth.xy[-1], "o", color="red", mec="white", ms=12, zorder=9,
                label="collision")
    shown = ["true"] + (["dead-reckoned"] if len(run.dvl) > 1 else []) + (
        ["SLAM"] if run.estimate is not None else [])
    paths = " and ".join([", ".join(shown[:-1]), shown[-1]] if len(shown) > 1 else shown)
    return _finish(fig, ax, f"{world.name}: sonar coverage; {paths} paths")


def _vmap_image(fig: plt.Figure, ax: plt.Axes, vmap, prior_logdet: float | None) -> None:  # type: ignore[no-untyped-def]
    """The virtual map by log det Sigma_v; cells still at the prior (never observed) grey, apart
    from the colour scale; occupied cells dark."""
    rows, cols = vmap.cov_xx.shape
    x0, y0 = vmap.origin_xy
    extent = (x0, x0 + cols * vmap.resolution_m, y0, y0 + rows * vmap.resolution_m)
    logdet = vmap.logdet
    unobserved = (np.zeros_like(logdet, dtype=bool) if prior_logdet is None
                  else logdet >= prior_logdet - 1e-9)
    shown = np.ma.masked_array(logdet, mask=unobserved)
    image = ax.imshow(shown, origin="lower", extent=extent, cmap=_VMAP_CMAP,
                      interpolation="nearest", zorder=1)
    ax.imshow(np.ma.masked_array(np.ones_like(logdet), mask=~unobserved), origin="lower",
              extent=extent, cmap=ListedColormap([UNOBSERVED]), interpolation="nearest",
              zorder=1)
    bar = fig.colorbar(image, ax=ax, shrink=0.7)
    bar.set_label("log det Sigma_v (natural log; Sigma_v in m^2)")
    if prior_logdet is not None:
        bar.ax.set_title(f"prior\n{prior_logdet:.1f}", fontsize=7)
        ax.fill([], [], color=UNOBSERVED, label="not observed (at the prior)")
    if vmap.classes is not None and (vmap.classes == 1).any():
        occupied = np.ma.masked_array(np.ones_like(logdet), mask=vmap.classes != 1)
        ax.imshow(occupied, origin="lower", extent=extent, cmap=ListedColormap(["0.1"]),
                  interpolation="nearest", zorder=2)
        ax.plot([], [], "s", color="0.1", ms=8, ls="none",
                label="occupied (the map's 2 m cells)")


def plot_virtual_map(vmap, world: World | None, trajectory: np.ndarray, out: Path,  # type: ignore[no-untyped-def]
                     prior_logdet: float | None = None) -> Path:
    """`vmap_figure`, saved to `out`."""
    return _save(vmap_figure(vmap, world, trajectory, prior_logdet), out)


def vmap_figure(vmap, world: World | None, trajectory: np.ndarray,  # type: ignore[no-untyped-def]
                prior_logdet: float | None = None) -> plt.Figure:
    """The virtual map coloured by log det Sigma_v, its occupied and unobserved cells, the
    structures and the keyframe trajectory: the cost map a mission will plan on. The axes span
    the world when it is known (the map itself reaches past it by the occupancy margin)."""
    rows, cols = vmap.cov_xx.shape
    size = (world.size_m if world is not None
            else (cols * vmap.resolution_m, rows * vmap.resolution_m))
    fig, ax = _figure(size)
    _vmap_image(fig, ax, vmap, prior_logdet)
    if world is not None:
        draw_world(ax, world, filled=False)
    else:
        ax.set_aspect("equal")
    if len(trajectory):
        ax.plot(trajectory[:, 0], trajectory[:, 1], color=ESTIMATE, lw=1.2, marker=".", ms=3,
                zorder=6, label="keyframes (SLAM estimate)")
    return _finish(fig, ax, "virtual map: how well a vehicle would be localised in each cell "
                   "(dark: well)")


def _ellipse_points(mean: np.ndarray, cov: np.ndarray, scale: float) -> np.ndarray:
    vals, vecs = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 48)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (mean[:, None] + vecs @ (np.sqrt(np.maximum(vals, 0))[:, None] * scale * circle)).T


def plot_mission(vmap, world: World, trace, candidates, title: str, out: Path,  # type: ignore[no-untyped-def]
                 ellipse_every_m: float = 15.0, replan_stamp_ns: int | None = None,
                 prior_logdet: float | None = None) -> Path:
    """`mission_figure`, saved to `out`."""
    return _save(mission_figure(vmap, world, trace, candidates, title, ellipse_every_m,
                                replan_stamp_ns, prior_logdet), out)


def mission_figure(vmap, world: World, trace, candidates, title: str,  # type: ignore[no-untyped-def]
                   ellipse_every_m: float = 15.0, replan_stamp_ns: int | None = None,
                   prior_logdet: float | None = None) -> plt.Figure:
    """The paper's Fig. 1 (bottom): the virtual map by log det, structures, start and goal, the
    true and estimated paths, 95 % confidence ellipses along the estimate, and the candidate
    actions of one replan (made at `replan_stamp_ns`, where the vehicle is marked)."""
    fig, ax = _figure(world.size_m)
    if vmap is not None:
        _vmap_image(fig, ax, vmap, prior_logdet)
    draw_world(ax, world)
    _path(ax, trace.truth[:, :2], "truth", "true path")
    _path(ax, trace.estimate[:, :2], "estimate", "estimated path (SLAM)")
    scale = np.sqrt(5.991)  # chi2(0.95, 2): the 95 % ellipse
    next_at = 0.0
    for d, mean, cov in zip(trace.distance_m, trace.estimate, trace.covariance, strict=True):
        if d >= next_at:
            pts = _ellipse_points(mean[:2], cov[:2, :2], scale)
            ax.plot(pts[:, 0], pts[:, 1], color=ELLIPSE, lw=0.9, zorder=6,
                    label="95 % confidence ellipses" if next_at == 0.0 else None)
            next_at = d + ellipse_every_m
    if candidates is not None:
        _draw_candidates(ax, trace, candidates, replan_stamp_ns)
    return _finish(fig, ax, title)


def _draw_candidates(ax: plt.Axes, trace, candidates, stamp_ns: int | None) -> None:  # type: ignore[no-untyped-def]
    """One replan's candidates: the chosen one as a broad, black-edged white band along the
    paths (drawn under them, it is wider than they are), the others thin grey; their targets;
    the vehicle there, as a ring (it may stand on the start)."""
    n = candidates.replan
    for i, c in enumerate(candidates.candidates):
        path = np.asarray(c.path)
        if i == candidates.chosen:
            ax.plot(path[:, 0], path[:, 1], lw=6, color=CHOSEN, alpha=0.75, zorder=4.5,
                    path_effects=[pe.Stroke(linewidth=8, foreground="black", alpha=0.5),
                                  pe.Normal()],
                    solid_capstyle="round", label=f"chosen candidate of replan {n} ({c.kind})")
        else:
            ax.plot(path[:, 0], path[:, 1], lw=0.9, color=OTHER, zorder=4)
        x, y = c.waypoint
        if c.kind == "pr":
            ax.annotate("", (x + 4 * np.cos(c.heading_rad), y + 4 * np.sin(c.heading_rad)),
                        (x, y), arrowprops={"arrowstyle": "->", "color": REVISIT, "lw": 2},
                        zorder=8)
        elif c.kind == "search":
            ax.plot(x, y, "s", color="gold", mec="black", ms=8, zorder=8)
        else:
            ax.plot(x, y, "D", color="lime", mec="black", ms=8, zorder=8)
    if len(candidates.candidates) > 1:
        ax.plot([], [], lw=0.9, color=OTHER, label=f"other candidates of replan {n}")
    kinds = {c.kind for c in candidates.candidates}
    if "sd" in kinds:
        ax.plot([], [], "D", color="lime", mec="black", ls="none",
                label="shortest-distance target")
    if "search" in kinds:
        ax.plot([], [], "s", color="gold", mec="black", ls="none",
                label="utility-search target (the roadmap path of best utility)")
    if "pr" in kinds:
        ax.plot([], [], color=REVISIT, marker=r"$\rightarrow$", ms=14, ls="none",
                label="place-revisiting target, arrow: the heading to arrive with")
    if stamp_ns is not None and len(trace.stamps_ns):
        k = min(int(np.searchsorted(trace.stamps_ns, stamp_ns)), len(trace.stamps_ns) - 1)
        x, y = trace.estimate[k, :2]
        ax.plot(x, y, "o", mfc="none", mec="black", mew=2.2, ms=16, zorder=9,
                label=f"vehicle (estimate) at replan {n}, t = {stamp_ns / 1e9:.0f} s")
