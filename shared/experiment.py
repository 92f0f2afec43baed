"""An experiment: a grid of seeded missions (env x goal x planner x prior seed x seed), the work
each Dask task does, and the tables the results live in.

What travels to a worker is bytes, never a path on the client's disk (see `vmnav experiment`'s
section in the README): the world file's text when the env is a file, the resolved config as
JSON, and the prior. A prior task explores on a worker and sends back a slim prior (the
last graph, every `slam/scan`, the last occupancy grid, patches applied: all a mission reads
of it); each
trial task receives those bytes as a Dask dependency (moved once to each worker that needs them)
and caches them in a file of the worker's temporary directory named by their digest. Workers
therefore need vmnav installed and nothing else: no shared storage. Only the client writes
OUT_DIR, each file through a temporary name and a rename, so OUT_DIR is consistent whenever the
client stops, and a trial is one file (`trials/<key>.parquet`): run twice, it is still one row.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from vmnav.shared import __version__, topics
from vmnav.shared.errors import ConfigError

SETTINGS_FILE = "experiment.json"
TRIALS_DIR, SERIES_DIR, PRIORS_DIR, RECORDINGS_DIR, WORLDS_DIR = (
    "trials", "series", "priors", "recordings", "worlds")


class ExperimentError(ConfigError):
    """An experiment's input or OUT_DIR does not fit: the message says what to change."""


# ---------------------------------------------------------------------------------------------
# The grid


@dataclass(frozen=True)
class Trial:
    env: str  # the world's name (a built-in name or the stem of its file)
    goal: int
    planner: str
    seed: int  # the mission's master seed
    prior_seed: int  # the seed of the exploration it starts from

    @property
    def key(self) -> str:
        return f"{self.env}-g{self.goal}-{self.planner}-p{self.prior_seed}-s{self.seed}"


@dataclass(frozen=True)
class WorldRef:
    """A world as a worker can load it: a built-in name, or a file's text shipped as bytes."""

    name: str
    text: str | None = None  # None: built in

    def materialise(self) -> str:
        """The argument `load_world` takes on this machine."""
        if self.text is None:
            return self.name
        digest = hashlib.sha256(self.text.encode()).hexdigest()[:16]
        path = _cache_dir() / "worlds" / digest / f"{self.name}.toml"
        _write_once(path, self.text.encode())
        return str(path)


@dataclass(frozen=True)
class Settings:
    """What decides a trial's outcome besides its grid coordinates. An OUT_DIR holds one."""

    mission_sim_s: float
    explore_sim_s: float
    config: dict[str, Any]  # the resolved vmnav config the missions start from
    worlds: dict[str, str]  # name -> sha256 of the world file's text
    # the resolved config of the explorations where it is not `config` (--explore-config)
    explore_config: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Grid:
    envs: tuple[str, ...]
    goals: tuple[int, ...]
    planners: tuple[str, ...]
    seeds: tuple[int, ...]
    prior_seeds: tuple[int, ...]

    def trials(self) -> list[Trial]:
        """Seed by seed: an experiment stopped half-way holds the same seeds of every pair."""
        return [Trial(env_name(e), g, p, s, ps) for s, ps, e, g, p in
                product(self.seeds, self.prior_seeds, self.envs, self.goals, self.planners)]


def env_name(env: str) -> str:
    """The name rows use for an env: a built-in name, or a world file's stem."""
    return Path(env).stem


def world_ref(env: str) -> WorldRef:
    """A WorldRef for a built-in name or a world file; an unknown one is an ExperimentError."""
    from vmnav.shared.world import WorldError, builtin_worlds, load_world

    try:
        load_world(env)
    except WorldError as exc:
        raise ExperimentError(f"unknown env {env!r}: {exc}") from None
    if env in builtin_worlds():
        return WorldRef(env)
    return WorldRef(Path(env).stem, Path(env).read_text())


def world_text(env: str) -> str:
    from vmnav.shared.world import builtin_worlds

    if env in builtin_worlds():
        from importlib.resources import files

        return (files("vmnav.shared.worlds") / f"{env}.toml").read_text()
    return Path(env).read_text()


def check_planners(planners: list[str]) -> None:
    from vmnav.services.planner.strategies import known_strategies

    known = known_strategies()  # built in, and installed plugins (vmnav.strategies)
    bad = [p for p in planners if p not in known]
    if bad:
        raise ExperimentError(f"unknown planner {', '.join(bad)}; the planner knows "
                              f"{', '.join(known)}")


def make_settings(envs: list[str], mission_sim_s: float, explore_sim_s: float,
                  config: Path | None, explore_config: Path | None = None) -> Settings:
    """`explore_config`: a file whose values replace `config`'s in the explorations only."""
    from vmnav.shared.config import load_config, with_file

    cfg = load_config(config)
    worlds = {env_name(e): hashlib.sha256(world_text(e).encode()).hexdigest()
              for e in envs}
    explore = (json.loads(with_file(cfg, explore_config).to_json())
               if explore_config is not None else None)
    return Settings(mission_sim_s, explore_sim_s, json.loads(cfg.to_json()), worlds, explore)


# ---------------------------------------------------------------------------------------------
# OUT_DIR


def atomic_write(path: Path, data: bytes) -> None:
    """Write `path` whole or not at all: a temporary dot-file beside it, then a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:  # Ctrl-C mid-write included: no half file, no litter
        tmp.unlink(missing_ok=True)
        raise


def _outcome_config(config: dict[str, Any]) -> dict[str, Any]:
    """The part of a resolved config that can change a trial's outcome: not how Zenoh runs
    (a trial runs in-process), so that a vmnav that starts services otherwise still grows the
    same grid."""
    return {k: v for k, v in config.items() if k != "zenoh"}


def open_out_dir(out: Path, settings: Settings) -> None:
    """Create OUT_DIR for `settings`, or check that it holds the same experiment. The grid may
    grow between runs (more seeds, another planner): its trials are added to the same tables."""
    settings_file = out / SETTINGS_FILE
    mine = settings.to_json()
    if settings_file.exists():
        try:
            theirs = json.loads(settings_file.read_text())["settings"]
        except (ValueError, KeyError):
            raise ExperimentError(f"{settings_file} is not an experiment's settings file") \
                from None
        # the grid may grow by an env: only the worlds both know must be the same files
        common = set(theirs.get("worlds", {})) & set(mine.get("worlds", {}))
        def outcome(s: dict[str, Any]) -> dict[str, Any]:
            explore = s.get("explore_config")
            return {**s, "worlds": {k: s["worlds"][k] for k in common},
                    "config": _outcome_config(s.get("config", {})),
                    "explore_config": None if explore is None else _outcome_config(explore)}

        differ = _differences(outcome(theirs), outcome(mine))
        if differ:
            raise ExperimentError(
                f"{out} holds another experiment (its {', '.join(differ[:3])} differ); use "
                "another OUT_DIR, or the same --config, --explore-config, --max-sim-time, "
                "--explore-sim-time and world files")
    elif out.exists() and any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise ExperimentError(f"{out} is not empty and holds no {SETTINGS_FILE}: not an "
                              "experiment's directory")
    for sub in (TRIALS_DIR, SERIES_DIR, PRIORS_DIR, RECORDINGS_DIR, WORLDS_DIR):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for tmp in (out / sub).glob(".*.tmp-*"):  # left by a client that was killed mid-write
            tmp.unlink(missing_ok=True)
    if not settings_file.exists():
        atomic_write(settings_file, json.dumps({"vmnav": __version__, "settings": mine},
                                               indent=1).encode())
    else:  # remember the worlds a grown grid added
        known = json.loads(settings_file.read_text())
        added = {k: v for k, v in mine["worlds"].items() if k not in known["settings"]["worlds"]}
        if added:
            known["settings"]["worlds"].update(added)
            atomic_write(settings_file, json.dumps(known, indent=1).encode())


def _differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out


def save_worlds(out: Path, envs: list[str]) -> None:
    """Each env's world file, so the report draws from OUT_DIR alone."""
    for e in envs:
        atomic_write(out / WORLDS_DIR / f"{env_name(e)}.toml", world_text(e).encode())


def done_keys(out: Path, retry_errors: bool = False) -> set[str]:
    """Keys of the trials OUT_DIR holds (without those that errored, when they are retried)."""
    files = {p.stem: p for p in (out / TRIALS_DIR).glob("*.parquet")}
    if not retry_errors:
        return set(files)
    import pyarrow.parquet as pq

    return {k for k, p in files.items()
            if pq.read_table(p, columns=["state"]).column("state")[0].as_py() != "error"}


def prior_path(out: Path, env: str, seed: int) -> Path:
    return out / PRIORS_DIR / f"explore-{env}-{seed}.mcap"


def write_prior(out: Path, env: str, seed: int, prior: PriorData) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    base = prior_path(out, env, seed)
    rows, cols = prior.vmap_logdet.shape
    x0, y0 = prior.vmap_origin_xy
    res = prior.vmap_resolution_m
    xs, ys = np.meshgrid(x0 + (np.arange(cols) + 0.5) * res, y0 + (np.arange(rows) + 0.5) * res)
    table = pa.table({"x_m": xs.ravel(), "y_m": ys.ravel(), "logdet": prior.vmap_logdet.ravel()})
    table = table.replace_schema_metadata({"resolution_m": str(res), "rows": str(rows),
                                           "cols": str(cols), "origin_x_m": str(x0),
                                           "origin_y_m": str(y0)})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write(base.with_suffix(".vmap.parquet"), sink.getvalue().to_pybytes())
    atomic_write(base.with_suffix(".json"), json.dumps(prior.summary, indent=1).encode())
    atomic_write(base, prior.data)  # last: its presence means the prior is complete


def read_prior(out: Path, env: str, seed: int) -> bytes | None:
    base = prior_path(out, env, seed)
    done = base.exists() and base.with_suffix(".vmap.parquet").exists()
    return base.read_bytes() if done else None


def write_trial(out: Path, result: TrialResult) -> None:
    """The trial's series, its recording (when kept), then its row: the row is written last,
    so a trial counts as done only when everything of it is in OUT_DIR."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    key = result.row["key"]

    def parquet(table: pa.Table) -> bytes:
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        return sink.getvalue().to_pybytes()

    series = {"key": [key] * len(result.series.get("distance_m", [])), **result.series}
    atomic_write(out / SERIES_DIR / f"{key}.parquet", parquet(pa.table(series)))
    if result.recording is not None:
        atomic_write(out / RECORDINGS_DIR / f"{key}.mcap", result.recording)
    row = {k: [v] for k, v in result.row.items()}
    row["utility_ms"] = pa.array([result.row["utility_ms"]], type=pa.list_(pa.float64()))
    atomic_write(out / TRIALS_DIR / f"{key}.parquet", parquet(pa.table(row)))


def read_trials(out: Path):  # type: ignore[no-untyped-def]
    """Every trial row of OUT_DIR as a pandas DataFrame (one file per trial, so one row each)."""
    import pandas as pd
    import pyarrow.parquet as pq

    files = sorted((out / TRIALS_DIR).glob("*.parquet"))
    if not files:
        return pd.DataFrame()
    return pd.concat([pq.read_table(p).to_pandas() for p in files], ignore_index=True)


def read_series(out: Path, keys: list[str] | None = None):  # type: ignore[no-untyped-def]
    import pandas as pd
    import pyarrow.parquet as pq

    files = sorted((out / SERIES_DIR).glob("*.parquet"))
    if keys is not None:
        wanted = set(keys)
        files = [p for p in files if p.stem in wanted]
    if not files:
        return pd.DataFrame()
    return pd.concat([pq.read_table(p).to_pandas() for p in files], ignore_index=True)


# ---------------------------------------------------------------------------------------------
# The tasks (run inside Dask workers)


@dataclass
class PriorData:
    data: bytes  # the slim prior, an MCAP file
    summary: dict[str, Any]  # `vmnav explore --json`'s summary, and the wall time
    vmap_logdet: np.ndarray
    vmap_origin_xy: tuple[float, float]
    vmap_resolution_m: float


@dataclass
class TrialResult:
    row: dict[str, Any]
    series: dict[str, list[float]] = field(default_factory=dict)
    recording: bytes | None = None


def _cache_dir() -> Path:
    return Path(tempfile.gettempdir()) / f"vmnav-experiment-{os.getuid()}"


def _write_once(path: Path, data: bytes) -> None:
    if not path.exists():
        atomic_write(path, data)


def cached_file(data: bytes, suffix: str) -> Path:
    """`data` as a file on this machine, named by its digest (written once per worker host)."""
    path = _cache_dir() / f"{hashlib.sha256(data).hexdigest()[:24]}{suffix}"
    _write_once(path, data)
    return path


def _config_file(settings: Settings, explore: bool = False) -> Path:
    """The missions' config as a file; with `explore`, the explorations' one."""
    config = settings.config
    if explore and settings.explore_config is not None:
        config = settings.explore_config
    return cached_file(json.dumps(config, sort_keys=True).encode(), ".json")


def slim_prior(recording: Path, out: Path) -> None:
    """What a mission reads of an exploration (`shared/prior.py`), with its metadata."""
    from vmnav.shared.bus import Envelope
    from vmnav.shared.prior import read_exploration
    from vmnav.shared.recording import RecordingWriter, read_metadata

    found = read_exploration(recording)
    last = [found.graph] if found.graph is not None else []
    if found.occupancy is not None:  # the patches made whole: the slim prior has one grid
        last.append(Envelope.wrap(topics.SLAM_OCCUPANCY, found.occupancy.stamp_ns,
                                  found.occupancy))
    writer = RecordingWriter(out, read_metadata(recording))
    try:
        for env in [*found.scans, *sorted(last, key=lambda e: e.stamp_ns)]:
            writer.write(env)
    finally:
        writer.close()


def explore_prior(world: WorldRef, seed: int, settings: Settings) -> PriorData:
    """Explore `world` with seed `seed` in this process; the slim prior and its virtual map."""
    from threadpoolctl import threadpool_limits

    from vmnav.services.mapper.builder import build
    from vmnav.services.mapper.service import params_of
    from vmnav.shared.config import load_config
    from vmnav.shared.missions import run_exploration
    from vmnav.shared.prior import load_prior

    tmp = Path(tempfile.mkdtemp(prefix="vmnav-explore-"))
    try:
        with threadpool_limits(1):
            wall0 = time.perf_counter()
            summary, _ = run_exploration(world.materialise(), seed, tmp / "explore.mcap",
                                         "inproc", settings.explore_sim_s,
                                         _config_file(settings, explore=True))
            summary["wall_s"] = round(time.perf_counter() - wall0, 2)
            slim_prior(tmp / "explore.mcap", tmp / "prior.mcap")
            prior = load_prior(tmp / "prior.mcap")
            stamp = max(prior.graph.stamps_ns, default=0)
            vm = build(prior.graph, prior.occupancy, params_of(load_config(_config_file(
                settings))), stamp)
        summary["worker_host"] = platform.node()
        return PriorData((tmp / "prior.mcap").read_bytes(), summary, np.asarray(vm.logdet),
                         tuple(map(float, vm.origin_xy)), float(vm.resolution_m))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


ROW_NUMBERS = ("distance_m", "sim_time_s", "uncertainty_mean", "uncertainty_max",
               "uncertainty_final", "rmse_m", "final_error_m", "replans", "revisits",
               "loops_accepted", "utility_ms_mean", "astar_ms_mean")


def _base_row(trial: Trial) -> dict[str, Any]:
    from vmnav.shared.runs import git_revision

    row: dict[str, Any] = {"key": trial.key, **asdict(trial), "state": "error", "reached": False,
                           "reason": ""}
    row.update({k: float("nan") for k in ROW_NUMBERS})
    row.update({"replans": -1, "revisits": -1, "loops_accepted": -1, "utility_ms": [],
                "wall_s": float("nan"), "worker_host": platform.node(),
                "omp_num_threads": os.environ.get("OMP_NUM_THREADS", ""), "vmnav": __version__,
                "git": git_revision()})
    return row


def error_row(trial: Trial, reason: str) -> dict[str, Any]:
    """The row of a trial that could not run (its exception, or the worker dying every time)."""
    row = _base_row(trial)
    row["reason"] = reason
    return row


def _utility_times_ms(record: Path) -> list[float]:
    from vmnav.shared.recording import iter_envelopes

    out = []
    for env in iter_envelopes(record):
        if env.topic == topics.timing("planner"):
            m = json.loads(env.payload)
            if m["name"] == "utility":
                out.append(m["wall_s"] * 1e3)
    return out


def run_trial(trial: Trial, world: WorldRef, prior: PriorData | bytes, settings: Settings,
              record: bool = False) -> TrialResult:
    """One seeded mission in this process (the in-process runner). A mission that fails or runs
    out of time is a result; an exception is an error row with its reason: never raised, so
    Dask does not retry what would fail again."""
    from threadpoolctl import threadpool_limits

    from vmnav.shared.missions import run_mission
    from vmnav.shared.runs import git_revision

    git_revision()  # the revision the worker's code comes from, before a trial can import more
    data = prior.data if isinstance(prior, PriorData) else prior
    tmp = Path(tempfile.mkdtemp(prefix="vmnav-trial-"))
    try:
        with threadpool_limits(1):
            rec = tmp / f"{trial.key}.mcap"
            outcome = run_mission(world.materialise(), trial.goal, trial.planner, trial.seed,
                                  cached_file(data, ".mcap"), "inproc", rec,
                                  settings.mission_sim_s, _config_file(settings))
        summary, trace = outcome.summary, outcome.trace
        assert summary is not None and trace is not None
        row = _base_row(trial)
        row.update({k: summary[k] for k in ("state", "reached", "reason", "sim_time_s")})
        # the report's figures unrounded (the summary rounds them to 4 decimals for printing)
        row.update({k: getattr(outcome.report, k) for k in ROW_NUMBERS if k != "sim_time_s"})
        row.update({"utility_ms": _utility_times_ms(rec), "wall_s": round(outcome.wall_s, 3)})
        series = {"distance_m": trace.distance_m.tolist(),
                  "uncertainty": trace.uncertainty.tolist(), "error_m": trace.error_m.tolist(),
                  "t_s": (trace.stamps_ns / 1e9).tolist(),
                  "x_m": trace.truth[:, 0].tolist(), "y_m": trace.truth[:, 1].tolist()}
        return TrialResult(row, series, rec.read_bytes() if record else None)
    except Exception as exc:  # noqa: BLE001 - a failed trial is a row, never a stopped experiment
        return TrialResult(error_row(trial, f"{type(exc).__name__}: {exc}"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
