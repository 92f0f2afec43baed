"""`vmnav experiment report`: OUT_DIR's tables to figures (PNG, SVG) and tables (Markdown, CSV)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rich.console import Console


def _vmaps(out_dir: Path):  # type: ignore[no-untyped-def]
    """(env, prior seed, the virtual map as a DataFrame with its grid in .attrs) per prior."""
    import pyarrow.parquet as pq

    from vmnav.shared.experiment import PRIORS_DIR

    for p in sorted((out_dir / PRIORS_DIR).glob("explore-*.vmap.parquet")):
        table = pq.read_table(p)
        df = table.to_pandas()
        df.attrs = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()
                    if not k.startswith(b"pandas")}
        stem = p.name.removeprefix("explore-").removesuffix(".vmap.parquet")
        env, seed = stem.rsplit("-", 1)
        yield env, int(seed), df


def _well_localised(out_dir: Path, vmaps: list[tuple[str, int, Any]]
                    ) -> dict[tuple[str, int], tuple[int, float]]:
    """Per prior (env, seed) of `vmaps` (`_vmaps`): its virtual map's observed cells and the
    share of them with log det Sigma_v <= 0, with the experiment's prior Sigma_0."""
    from vmnav.shared.analysis import well_localised
    from vmnav.shared.config import load_config
    from vmnav.shared.experiment import SETTINGS_FILE

    settings = json.loads((out_dir / SETTINGS_FILE).read_text()).get("settings", {})
    sigma = settings.get("config", {}).get("mapper", {}).get(
        "prior_sigma_m", load_config().mapper.prior_sigma_m)
    return {(env, seed): well_localised(vmap.logdet.to_numpy(), float(sigma))
            for env, seed, vmap in vmaps}


def write_report(out_dir: Path, dest: Path, console: Console) -> list[Path]:
    from vmnav.cli.experiment_plots import plot_curves, plot_virtual_map
    from vmnav.shared.experiment import (
        PRIORS_DIR,
        SETTINGS_FILE,
        WORLDS_DIR,
        ExperimentError,
        read_series,
        read_trials,
    )
    from vmnav.shared.experiment_report import markdown, prior_table, summary_table, table_one
    from vmnav.shared.world import load_world

    if not (out_dir / SETTINGS_FILE).exists():
        raise ExperimentError(f"{out_dir} is not an experiment's directory (no {SETTINGS_FILE});"
                              " run `vmnav experiment run` first")
    trials = read_trials(out_dir)
    if trials.empty:
        raise ExperimentError(f"{out_dir} holds no trials yet")
    dest.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    series = read_series(out_dir)

    summary = summary_table(trials)
    table = table_one(trials)
    outcomes = (trials.groupby(["env", "goal", "planner"])
                .agg(trials=("key", "size"), reached=("reached", "sum"),
                     uncertainty_mean=("uncertainty_mean", "mean"), rmse_m=("rmse_m", "mean"),
                     distance_m=("distance_m", "mean"), revisits=("revisits", "mean"))
                .reset_index())
    summaries = [json.loads(p.read_text())
                 for p in sorted((out_dir / PRIORS_DIR).glob("explore-*.json"))]
    vmaps = list(_vmaps(out_dir))  # read once: for the priors' table and their figures
    shares = _well_localised(out_dir, vmaps)
    for sm in summaries:  # what the prior's virtual map knows well
        sm["vm_observed_cells"], sm["vm_share_logdet_le0"] = shares.get(
            (sm.get("env"), sm.get("seed")), (None, float("nan")))
    priors = prior_table(summaries)
    for name, df in (("summary", summary), ("table1", table), ("planners", outcomes),
                     ("priors", priors)):
        for suffix, text in ((".csv", df.to_csv(index=False)), (".md", markdown(df))):
            path = dest / f"{name}{suffix}"
            path.write_text(text)
            written.append(path)
    worlds = {p.stem: load_world(p) for p in (out_dir / WORLDS_DIR).glob("*.toml")}
    for env, g in trials.groupby("env"):
        written += plot_curves(env, g, series, dest / f"curves-{env}")
    for env, seed, vmap in vmaps:
        of_prior = trials[(trials.env == env) & (trials.prior_seed == seed)]
        if env in worlds:
            written += plot_virtual_map(vmap, worlds[env], series, of_prior,
                                        f"{env}: virtual map of prior seed {seed}, start, "
                                        "goals and the trials' true paths",
                                        dest / f"vmap-{env}-{seed}")
    errors = int((trials.state == "error").sum())
    console.print(f"{len(trials)} trials ({int(trials.reached.sum())} reached, {errors} "
                  f"errors) -> {len(written)} files in {dest}")
    if not summary.empty:
        console.print(markdown(summary[["env", "goal", "pair", "pairs", "uncertainty_mean_ratio",
                                        "uncertainty_mean_lo", "uncertainty_mean_hi",
                                        "uncertainty_final_ratio", "rmse_m_ratio", "rmse_m_lo",
                                        "rmse_m_hi", "distance_m_ratio"]]))
    return written
