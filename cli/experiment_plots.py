"""The figures of `vmnav experiment report` (PNG and SVG), drawn from OUT_DIR's tables alone."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vmnav.cli.plots import draw_world  # noqa: E402
from vmnav.shared.experiment_report import ReportParams, mean_curve  # noqa: E402
from vmnav.shared.world import World  # noqa: E402

PLANNER_COLOURS = {"vm": "tab:blue", "sd": "tab:orange", "em": "tab:green"}
PANELS = (("uncertainty", "pose uncertainty det(Sigma)^(1/3)"), ("error_m", "position error (m)"))


def _colour(planner: str, i: int) -> str:
    return PLANNER_COLOURS.get(planner, f"C{(i + 3) % 10}")


def _save(fig: plt.Figure, base: Path) -> list[Path]:
    fig.tight_layout()
    out = [base.with_suffix(".png"), base.with_suffix(".svg")]
    for p in out:
        fig.savefig(p, dpi=110)
    plt.close(fig)
    return out


def plot_curves(env: str, trials, series, base: Path,  # type: ignore[no-untyped-def]
                params: ReportParams | None = None) -> list[Path]:
    """The paper's Figs. 5-7 for one environment: one column per goal, uncertainty on top and
    position error below, against distance travelled; each planner's mean with a +-1 sigma
    band over its trials that reached the goal."""
    goals = sorted(trials.goal.unique())
    planners = sorted(trials.planner.unique(), key=lambda p: (p not in PLANNER_COLOURS, p))
    fig, axes = plt.subplots(2, len(goals), figsize=(4.8 * len(goals), 6.4), squeeze=False,
                             sharex="col")
    for c, goal in enumerate(goals):
        for r, (metric, label) in enumerate(PANELS):
            ax = axes[r][c]
            for i, planner in enumerate(planners):
                rows = trials[(trials.goal == goal) & (trials.planner == planner)
                              & trials.reached]
                d, mean, sigma, n = mean_curve(series[series.key.isin(rows.key)], metric, params)
                if n == 0:
                    continue
                colour = _colour(planner, i)
                ax.plot(d, mean, color=colour, lw=1.6, label=f"{planner.upper()} ({n} trials)")
                ax.fill_between(d, mean - sigma, mean + sigma, color=colour, alpha=0.2, lw=0)
            if r == 0:
                ax.set_title(f"{env}, goal {goal}")
            if r == len(PANELS) - 1:
                ax.set_xlabel("distance travelled (m)")
            if c == 0:
                ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if ax.has_data():
                ax.legend(fontsize=8)
    return _save(fig, base)


def plot_virtual_map(vmap, world: World, series, trials, title: str,  # type: ignore[no-untyped-def]
                     base: Path) -> list[Path]:
    """The paper's Fig. 4: the virtual map of a prior (log det of each cell's covariance), the
    structures, the start and the goals, and the true paths its trials drove, by planner."""
    rows, cols = int(vmap.attrs["rows"]), int(vmap.attrs["cols"])
    res = float(vmap.attrs["resolution_m"])
    x0, y0 = float(vmap.attrs["origin_x_m"]), float(vmap.attrs["origin_y_m"])
    logdet = vmap.logdet.to_numpy(float).reshape(rows, cols)
    fig, ax = plt.subplots(figsize=(10, 10 * world.size_m[1] / world.size_m[0] + 1))
    image = ax.imshow(logdet, origin="lower", extent=(x0, x0 + cols * res, y0, y0 + rows * res),
                      cmap="viridis", interpolation="nearest", zorder=1)
    fig.colorbar(image, ax=ax, shrink=0.7, label="log det Sigma_v (m^4)")
    draw_world(ax, world)
    planners = sorted(trials.planner.unique(), key=lambda p: (p not in PLANNER_COLOURS, p))
    for i, planner in enumerate(planners):
        keys = trials[trials.planner == planner].key
        first = True
        for _, g in series[series.key.isin(keys)].groupby("key"):
            ax.plot(g.x_m, g.y_m, color=_colour(planner, i), lw=1.0, alpha=0.7, zorder=4,
                    label=f"{planner.upper()} true paths" if first else None)
            first = False
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, base)
