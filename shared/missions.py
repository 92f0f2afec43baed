"""One exploration or one mission, run and summarised: what `vmnav explore` and `vmnav mission`
print with `--json`, and what each trial of `vmnav experiment` runs inside a Dask worker.

The launcher is a parameter (the CLI passes one with a progress bar), so both paths share these
functions and give the same numbers for the same seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vmnav.shared.analysis import (
    MissionReport,
    MissionTrace,
    SlamReport,
    read_mission,
    slam_report,
)
from vmnav.shared.config import VmnavConfig, load_config
from vmnav.shared.lockstep import RunResult
from vmnav.shared.recording import read_metadata
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

Launcher = Callable[..., RunResult]
"""launch(graph_name, services, cfg, runner, record, run_id=None, spawn=True, command=None)
-> RunResult"""


def _plain_launch(graph_name: str, services: tuple[str, ...], cfg: VmnavConfig, runner: str,
                  record: Path, run_id: str | None = None, spawn: bool = True,
                  command: str | None = None) -> RunResult:
    return launch(graph_name, services, cfg, runner, record, None, run_id, spawn, command)


def explore_config(env: str, seed: int, max_sim_time_s: float,
                   config: Path | None = None) -> VmnavConfig:
    """An exploration's config: guidance steers on the truth (teleoperated, the paper's way) or
    on SLAM's estimate, as `mission.explore_steer_on` says; SLAM runs either way."""
    base = load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time_s},
                       mission={"world": env, "route": "explore"})
    source = "sim/truth" if base.mission.explore_steer_on == "truth" else "slam/pose"
    return base.with_overrides(control={"pose_source": source})


def run_exploration(env: str, seed: int, out_file: Path, runner: str, max_sim_time_s: float,
                    config: Path | None = None,
                    launcher: Launcher = _plain_launch, command: str | None = None
                    ) -> tuple[dict[str, Any], SlamReport]:
    """Explore ENV with SLAM in the loop, recorded to `out_file`; its summary and SLAM report.
    `command`: the command line that makes this exploration (its recording's vmnav.run)."""
    cfg = explore_config(env, seed, max_sim_time_s, config)
    result = launcher("explore", graph("explore"), cfg, runner, out_file, command=command)
    report = slam_report(out_file)
    summary = {"env": Path(env).stem, "seed": seed, "runner": runner,
               "state": result.status.state if result.status else "none",
               "stop_reason": result.stop_reason,
               "sim_time_s": result.end_ns / 1e9, **report.to_json(),
               "recording": str(out_file)}
    return summary, report


def mission_config(env: str, goal: int, planner: str, seed: int, prior: Path,
                   max_sim_time_s: float, config: Path | None = None,
                   zenoh_config: Path | None = None) -> VmnavConfig:
    return load_config(config, run={"seed": seed, "max_sim_time_s": max_sim_time_s},
                       mission={"world": env, "route": "planner", "goal": goal,
                                "prior": str(prior)},
                       planner={"strategy": planner}, control={"pose_source": "slam/pose"},
                       zenoh={"config_file": zenoh_config} if zenoh_config else {})


@dataclass
class MissionOutcome:
    result: RunResult
    wall_s: float
    summary: dict[str, Any] | None  # None when the services ran elsewhere (--attach)
    report: MissionReport | None = None
    trace: MissionTrace | None = None


def run_mission(env: str, goal: int, planner: str, seed: int, prior: Path, runner: str,
                record: Path, max_sim_time_s: float, config: Path | None = None,
                zenoh_config: Path | None = None, run_id: str | None = None, spawn: bool = True,
                launcher: Launcher = _plain_launch,
                draw: Callable[[Path, MissionTrace], Path] | None = None) -> MissionOutcome:
    """Plan and drive to goal `goal` of ENV from `prior`, recorded to `record`; the summary that
    `vmnav mission --json` prints. `draw(record, trace)` draws the mission and returns its PNG."""
    cfg = mission_config(env, goal, planner, seed, prior, max_sim_time_s, config, zenoh_config)
    wall0 = time.perf_counter()
    result = launcher("mission", graph("mission"), cfg, runner, record, run_id, spawn)
    wall = time.perf_counter() - wall0
    if not spawn:
        return MissionOutcome(result, wall, None)
    _, trace, report = read_mission(record)  # one read of the recording
    status = result.status
    state = status.state if status else "none"
    png = draw(record, trace) if draw else None
    reason = status.reason if status else ""
    if state not in ("reached", "failed"):
        reason = {"time-limit": f"the time limit ({max_sim_time_s:g} s simulated) ran out",
                  "interrupted": "interrupted"}.get(result.stop_reason, result.stop_reason)
    summary = {"env": Path(env).stem, "goal": goal, "planner": planner, "seed": seed,
               "runner": runner, "reached": state == "reached", "state": state, "reason": reason,
               "sim_time_s": result.end_ns / 1e9, "wall_s": round(wall, 2), **report.to_json(),
               "prior": str(prior), "recording": str(record),
               "png": str(png) if png is not None else None}
    swaps = read_metadata(record).get("vmnav.swaps")
    if swaps:  # the services swapped for this run, with their packages, as the recording says
        summary["swaps"] = swaps
    return MissionOutcome(result, wall, summary, report, trace)
