"""The numbers of an experiment's report, from its tables alone: the planners' ratios with a
paired bootstrap confidence interval, Table I (utility evaluation time), and the mean curves of
uncertainty and position error against distance travelled (the paper's Figs. 5-7)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from vmnav.shared.rng import rng_for

PAIR_KEYS = ("prior_seed", "seed")  # what two planners' trials share when they are paired
# the ratios the summary reports (the experiment issue's evidence: mean and final
# det(Sigma)^(1/3), RMSE, distance), each over the trials both planners reached
METRICS = ("uncertainty_mean", "uncertainty_final", "rmse_m", "distance_m")


@dataclass(frozen=True)
class ReportParams:
    """How the report summarises (not a paper value: the paper reports means and plots only)."""

    bootstrap_resamples: int = 2000
    confidence: float = 0.95
    bootstrap_seed: int = 0
    distance_step_m: float = 1.0  # the common distance axis the mean curves are drawn on
    min_share: float = 0.5  # a curve ends where fewer than this share of its trials remain


def paired_ratio(num: np.ndarray, den: np.ndarray, params: ReportParams,
                 purpose: str) -> tuple[float, float, float]:
    """mean(num) / mean(den) over paired trials, and its bootstrap confidence interval: the
    pairs are resampled together, so the seed-to-seed variation both planners share cancels."""
    n = len(num)
    ratio = float(np.mean(num) / np.mean(den))
    if n < 2:
        return ratio, float("nan"), float("nan")
    rng = rng_for(params.bootstrap_seed, "experiment", f"bootstrap/{purpose}")
    idx = rng.integers(0, n, size=(params.bootstrap_resamples, n))
    boot = num[idx].mean(axis=1) / den[idx].mean(axis=1)
    tail = (1.0 - params.confidence) / 2 * 100
    lo, hi = np.percentile(boot, [tail, 100 - tail])
    return ratio, float(lo), float(hi)


def summary_table(trials, baselines: tuple[str, ...] = ("sd", "em"),  # type: ignore[no-untyped-def]
                  references: tuple[str, ...] | None = None,
                  params: ReportParams | None = None):
    """Per env and goal, each reference planner / each baseline present: the ratio of mean
    uncertainty and of RMSE over the trials both reached, with a paired bootstrap interval.
    References: every planner of the trials that is not a baseline (`vm` first)."""
    import pandas as pd

    params = params or ReportParams()
    if references is None:
        present = sorted(set(trials.planner) - set(baselines))
        references = tuple(sorted(present, key=lambda p: (p != "vm", p)))
    rows = []
    for (env, goal), g in trials.groupby(["env", "goal"], sort=True):
        for reference, base in itertools.product(references, baselines):
            ref = g[g.planner == reference].set_index(list(PAIR_KEYS))
            other = g[g.planner == base].set_index(list(PAIR_KEYS))
            if ref.empty or other.empty:
                continue
            both = ref.add_suffix("_a").join(other.add_suffix("_b"), how="inner")
            both = both[both.reached_a & both.reached_b]
            row = {"env": env, "goal": int(goal), "pair": f"{reference}/{base}",
                   "pairs": len(both), "reached": int(ref.reached.sum()),
                   "trials": len(ref), "reached_base": int(other.reached.sum()),
                   "trials_base": len(other)}
            # vm's resampling stream is named as it was before other references were reported
            which = base if reference == "vm" else f"{reference}/{base}"
            for m in METRICS:
                if len(both):
                    r, lo, hi = paired_ratio(both[f"{m}_a"].to_numpy(float),
                                             both[f"{m}_b"].to_numpy(float), params,
                                             f"{env}/{goal}/{which}/{m}")
                else:
                    r = lo = hi = float("nan")
                row.update({f"{m}_ratio": r, f"{m}_lo": lo, f"{m}_hi": hi})
            rows.append(row)
    return pd.DataFrame(rows)


def table_one(trials):  # type: ignore[no-untyped-def]
    """Table I: utility evaluation time per replan (ms), mean and sigma over every replan of
    every trial, per env, goal and planner."""
    import pandas as pd

    rows = []
    for (env, goal, planner), g in trials.groupby(["env", "goal", "planner"], sort=True):
        times = np.concatenate([np.asarray(t, dtype=float) for t in g.utility_ms] or [[]])
        rows.append({"env": env, "goal": int(goal), "planner": planner, "trials": len(g),
                     "replans": len(times),
                     "utility_ms_mean": float(times.mean()) if len(times) else float("nan"),
                     "utility_ms_sigma": float(times.std(ddof=1)) if len(times) > 1
                     else float("nan")})
    return pd.DataFrame(rows)


def mean_curve(series, metric: str, params: ReportParams | None = None  # type: ignore[no-untyped-def]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(distance, mean, sigma, trials) of `metric` over the trials in `series`, each trial
    interpolated on a common distance axis and averaged where enough of them got that far."""
    params = params or ReportParams()
    per_trial = [(g.distance_m.to_numpy(float), g[metric].to_numpy(float))
                 for _, g in series.groupby("key", sort=True) if len(g) > 1]
    if not per_trial:
        return np.zeros(0), np.zeros(0), np.zeros(0), 0
    end = max(d[-1] for d, _ in per_trial)
    axis = np.arange(0.0, end + params.distance_step_m, params.distance_step_m)
    stack = np.full((len(per_trial), len(axis)), np.nan)
    for i, (d, v) in enumerate(per_trial):
        d, first = np.unique(d, return_index=True)  # standing still: one sample per distance
        inside = axis <= d[-1]
        stack[i, inside] = np.interp(axis[inside], d, v[first])
    enough = np.sum(~np.isnan(stack), axis=0) >= max(1, params.min_share * len(per_trial))
    stack = stack[:, enough]
    with np.errstate(invalid="ignore"):
        return (axis[enough], np.nanmean(stack, axis=0), np.nanstd(stack, axis=0),
                len(per_trial))


def markdown(df, floats: str = "{:.3f}") -> str:  # type: ignore[no-untyped-def]
    """A DataFrame as a GitHub Markdown table (no extra dependency)."""
    cols = list(df.columns)

    def cell(v: object) -> str:
        return floats.format(v) if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |"
              for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


PRIOR_COLUMNS = (
    "env", "seed", "keyframes", "loops_accepted", "graph_rmse_m", "slam_rmse_m",
    "dead_reckoning_rmse_m", "dr_over_graph", "graph_ate_m", "dead_reckoning_ate_m",
    "dr_over_graph_ate", "anchor_heading_error_deg", "anchor_floor_m", "worst_loop_error_m",
    "mean_nees", "online_nees", "vm_observed_cells", "vm_share_logdet_le0")


def prior_table(summaries: list[dict]):  # type: ignore[no-untyped-def,type-arg]
    """One row per prior exploration from its summary (OUT_DIR/priors/*.json): its SLAM
    against the truth and dead reckoning, raw and after the best rigid fit (ATE), and the
    first keyframe's heading error with the RMSE it alone gives, and its virtual map's
    observed cells with the share of them with log det Sigma_v <= 0 (about 1 m or better). A
    figure an older summary lacks is NaN."""
    import pandas as pd

    df = pd.DataFrame(summaries).reindex(columns=[c for c in PRIOR_COLUMNS
                                                  if not c.startswith("dr_over")])
    df["dr_over_graph"] = df.dead_reckoning_rmse_m / df.graph_rmse_m
    df["dr_over_graph_ate"] = df.dead_reckoning_ate_m / df.graph_ate_m
    return df.reindex(columns=list(PRIOR_COLUMNS)).sort_values(["env", "seed"]).reset_index(
        drop=True)
