"""`vmnav bench mission`: a whole mission under both runners, as a user waits for it.

Per run: start-up, from the launch until simulated time passes `STARTUP_SIM_S` (what a run does
once: processes, imports, Zenoh sessions, the prior, the first virtual map, the planner's
roadmap: the vehicle starts moving only after all that), also the time to the first tick alone;
the real-time factor of the ticks after start-up (simulated over wall seconds); the peak
resident memory of all the run's processes together, sampled every 0.1 s. Figures are
medians over repeated runs; wall time is measured here only, never asserted in tests.

Every run is a fresh process (spawned, not forked), as `vmnav mission` is: a repeat in the same
process would find vmnav, GTSAM, open3d and scikit-learn already imported, and report a start-up
no user sees. Its start-up counts from the moment the parent spawns it.
"""

from __future__ import annotations

import multiprocessing
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil
from rich.console import Console
from rich.table import Table

from vmnav.shared.config import load_config
from vmnav.shared.errors import RunError
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

MIB = 1024 * 1024
STARTUP_SIM_S = 1.0


class MemorySampler:
    """Peak memory of this process and all its descendants together, two ways: the summed
    resident sets (pages that processes share, such as libraries, count once per process: an
    upper bound) and the summed proportional sets (a shared page split among its users: what
    the run takes from the machine). The list of processes is refreshed every second (that scans
    all of /proc), their memory read every `period_s`."""

    def __init__(self, period_s: float = 0.2, pid: int | None = None) -> None:
        self.period_s = period_s
        self.pid = pid  # the root process: this one when None
        self.peak_rss = 0
        self.peak_pss = 0
        self.peak_processes = 0
        self._procs: list[psutil.Process] = []
        self._listed = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _sample(self) -> None:
        if time.monotonic() - self._listed > 1.0:
            try:
                root = psutil.Process(self.pid)
                self._procs = [root, *root.children(recursive=True)]
            except psutil.Error:  # the root ended
                self._procs = []
            self._listed = time.monotonic()
        rss, pss, n = 0, 0, 0
        for proc in self._procs:
            try:
                full = proc.memory_full_info()
            except psutil.Error:  # a process that just ended
                continue
            rss, pss, n = rss + full.rss, pss + full.pss, n + 1
        self.peak_pss = max(self.peak_pss, pss)
        if rss > self.peak_rss:
            self.peak_rss, self.peak_processes = rss, n

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()

    def __enter__(self) -> MemorySampler:
        self._sample()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def mission_once(world: str, goal: int, prior: Path, runner: str, max_sim_s: float,
                 out: Path, t0: float | None = None) -> dict[str, Any]:
    """One mission: start-up, running real-time factor, how it ended. `t0` (time.monotonic(),
    one clock for every process of the machine) is when the run was asked for: now when None."""
    t0 = time.monotonic() if t0 is None else t0
    cfg = load_config(run={"max_sim_time_s": max_sim_s},
                      mission={"world": world, "route": "planner", "goal": goal,
                               "prior": str(prior)},
                      control={"pose_source": "slam/pose"})
    stamps: list[tuple[float, int]] = []

    def on_tick(t_ns: int, status: Any) -> None:
        stamps.append((time.monotonic(), t_ns))

    result = launch("mission", graph("mission"), cfg, runner, out, on_tick)
    wall = time.monotonic() - t0
    (w0, s0) = next(s for s in stamps if s[1] >= STARTUP_SIM_S * 1e9)
    w1, s1 = stamps[-1]
    return {"startup_s": w0 - t0, "first_tick_s": stamps[0][0] - t0,
            "rtf": (s1 - s0) / 1e9 / (w1 - w0), "wall_s": wall,
            "sim_s": result.end_ns / 1e9, "ticks": result.ticks,
            "state": result.status.state if result.status else "none"}


def _child(conn: Any, *args: Any) -> None:
    try:
        conn.send(("ok", mission_once(*args)))
    except BaseException as exc:  # reported by the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def fresh_mission(world: str, goal: int, prior: Path, runner: str, max_sim_s: float,
                  out: Path) -> dict[str, Any]:
    """`mission_once` in a freshly spawned process, with the peak memory of it and all its
    children: the run's processes (not this one, idle meanwhile, nor multiprocessing's
    resource tracker)."""
    spawn = multiprocessing.get_context("spawn")
    receive, send = spawn.Pipe(duplex=False)
    child = spawn.Process(target=_child, args=(send, world, goal, prior, runner, max_sim_s,
                                               out, time.monotonic()))
    child.start()
    send.close()
    with MemorySampler(pid=child.pid) as mem:
        try:
            kind, r = receive.recv()
        except EOFError:  # it died without a word (killed, out of memory)
            kind, r = "error", "its process ended with no result"
        child.join()
    if kind != "ok":
        raise RunError(f"the benchmark's {runner} mission failed: {r} (exit code "
                       f"{child.exitcode})")
    return {**r, "peak_rss_mib": mem.peak_rss / MIB, "peak_pss_mib": mem.peak_pss / MIB,
            "processes": mem.peak_processes}


def bench_mission(world: str, goal: int, prior: Path, runners: list[str], repeats: int,
                  max_sim_s: float, console: Console) -> dict[str, Any]:
    results: dict[str, Any] = {"world": world, "goal": goal, "prior": str(prior),
                               "repeats": repeats}
    with tempfile.TemporaryDirectory() as tmp:
        for runner in runners:
            runs = []
            for i in range(repeats):
                r = fresh_mission(world, goal, prior, runner, max_sim_s,
                                  Path(tmp) / f"mission-{runner}-{i}.mcap")
                runs.append(r)
                console.print(f"mission {runner} run {i + 1}/{repeats}: start-up "
                              f"{r['startup_s']:.1f} s, {r['rtf']:.1f}x real time, "
                              f"{r['sim_s']:.0f} s simulated ({r['state']}), peak "
                              f"{r['peak_pss_mib']:.0f} MiB PSS, {r['peak_rss_mib']:.0f} MiB RSS "
                              f"in {r['processes']} processes")
            results[runner] = {
                key: statistics.median(r[key] for r in runs)
                for key in ("startup_s", "first_tick_s", "rtf", "wall_s", "sim_s",
                            "peak_rss_mib", "peak_pss_mib")
            }
            results[runner]["runs"] = runs
    table = Table("runner", "start-up s", "first tick s", "x real time", "wall s", "sim s",
                  "peak PSS MiB", "peak RSS MiB",
                  title=f"vmnav bench mission: {Path(world).stem}, goal {goal} "
                        f"(medians of {repeats})")
    for runner in runners:
        m = results[runner]
        table.add_row(runner, f"{m['startup_s']:.1f}", f"{m['first_tick_s']:.1f}",
                      f"{m['rtf']:.1f}", f"{m['wall_s']:.0f}",
                      f"{m['sim_s']:.0f}", f"{m['peak_pss_mib']:.0f}", f"{m['peak_rss_mib']:.0f}")
    console.print(table)
    return results
