"""Running an experiment's grid on a Dask cluster: a LocalCluster of single-threaded worker
processes (one per core) by default, or an existing scheduler.

The scheduler retries a task whose worker died (`distributed.scheduler.allowed-failures`, 3 by
default); a trial whose workers died every time becomes an error row. Results come back to this
process, which alone writes OUT_DIR (`shared/experiment.py`), so a trial is never counted twice.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vmnav.shared.errors import RunError
from vmnav.shared.experiment import (
    Grid,
    PriorData,
    Settings,
    Trial,
    TrialResult,
    WorldRef,
    done_keys,
    error_row,
    explore_prior,
    prior_path,
    read_prior,
    run_trial,
    write_prior,
    write_trial,
)

WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
"""Every worker is single-threaded: k-means (scikit-learn) and BLAS on one thread, so that a
trial's numbers do not depend on the machine it ran on."""


def connect(scheduler: str | None, workers: int | None, timeout_s: float = 10.0):  # type: ignore[no-untyped-def]
    """A Dask client: on `scheduler` when given, else on a new LocalCluster of `workers`
    single-threaded processes (default: one per core). Returns (client, cluster or None)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise RunError(f"cannot reach the Dask scheduler at {scheduler}: "
                           f"{str(exc).splitlines()[0]}") from None
        try:
            client.wait_for_workers(1, timeout=max(timeout_s, 10.0))
        except TimeoutError:
            client.close()
            raise RunError(f"the Dask scheduler at {scheduler} has no workers (start some with "
                           f"`dask worker {scheduler} --nthreads 1`)") from None
        return client, None
    n = workers or os.cpu_count() or 1
    os.environ.update(WORKER_ENV)  # the worker processes inherit it
    # Ctrl-C reaches the whole process group: the workers ignore it (an ignored SIGINT stays
    # ignored in a new Python process) and this process stops them in order
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR,
                               env=WORKER_ENV,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    finally:
        signal.signal(signal.SIGINT, handler)
    return Client(cluster), cluster


@dataclass
class Counts:
    total: int  # trials of the grid
    skipped: int = 0  # already in OUT_DIR
    done: int = 0  # rows written by this run
    failed: int = 0  # of those, missions that did not reach their goal or could not run
    errors: int = 0  # of those, trials that could not run


Event = Callable[[str, Counts, dict[str, Any] | None], None]
"""on_event(kind, counts, row): kind is "start", "prior" (row: the exploration summary),
"trial" (row: the trial's row)."""


def run_grid(client, out: Path, grid: Grid, settings: Settings,  # type: ignore[no-untyped-def]
             worlds: dict[str, WorldRef], record: bool = False, retry_errors: bool = False,
             on_event: Event | None = None, stop: threading.Event | None = None) -> Counts:
    """Run every trial of `grid` that OUT_DIR does not hold yet; write each result as it comes.
    `stop` set (by a SIGINT handler) ends the run with KeyboardInterrupt at the next result,
    even where a library caught the KeyboardInterrupt the handler raised."""
    from distributed import as_completed

    def emit(kind: str, row: dict[str, Any] | None = None) -> None:
        if on_event:
            on_event(kind, counts, row)

    trials = grid.trials()
    have = done_keys(out, retry_errors)
    todo = [t for t in trials if t.key not in have]
    counts = Counts(len(trials), skipped=len(trials) - len(todo))
    emit("start")
    if not todo:
        return counts
    priors: dict[tuple[str, int], Any] = {}
    kinds: dict[str, tuple[str, Any]] = {}
    for env, seed in sorted({(t.env, t.prior_seed) for t in todo}):
        stored = read_prior(out, env, seed)
        if stored is not None:
            priors[(env, seed)] = client.scatter(stored, hash=False)
        else:
            fut = client.submit(explore_prior, worlds[env], seed, settings, pure=False,
                                key=f"prior-{env}-{seed}-{os.urandom(4).hex()}", priority=10)
            priors[(env, seed)] = fut
            kinds[fut.key] = ("prior", (env, seed))
    futures = []
    for t in todo:
        fut = client.submit(run_trial, t, worlds[t.env], priors[(t.env, t.prior_seed)],
                            settings, record, pure=False,
                            key=f"trial-{t.key}-{os.urandom(4).hex()}")
        kinds[fut.key] = ("trial", t)
        futures.append(fut)
    pending = as_completed([*[f for f in priors.values() if f.key in kinds], *futures])
    try:
        for fut in _until_stopped(pending, stop):
            kind, what = kinds[fut.key]
            if kind == "prior":
                if fut.status == "finished":
                    env, seed = what
                    data: PriorData = fut.result()
                    data.summary["recording"] = str(prior_path(out, env, seed))
                    write_prior(out, env, seed, data)
                    emit("prior", data.summary)
                continue  # a failed exploration: its trials fail with its reason
            result = _trial_result(fut, what, priors[(what.env, what.prior_seed)])
            write_trial(out, result)
            counts.done += 1
            counts.failed += result.row["state"] != "reached"
            counts.errors += result.row["state"] == "error"
            emit("trial", result.row)
            fut.release()
    finally:
        client.cancel([*futures, *priors.values()])
    return counts


def _until_stopped(pending, stop: threading.Event | None):  # type: ignore[no-untyped-def]
    """The futures of `pending` as they complete, checking `stop` every 0.1 s while waiting."""
    if stop is None:
        yield from pending
        return
    while True:
        if stop.is_set():
            raise KeyboardInterrupt
        if pending.has_ready():
            yield next(pending)
        elif pending.is_empty():
            return
        else:
            stop.wait(0.1)


def _trial_result(fut, trial: Trial, prior_fut) -> TrialResult:  # type: ignore[no-untyped-def]
    if fut.status == "finished":
        return fut.result()
    exc = fut.exception()
    from distributed import KilledWorker

    if getattr(prior_fut, "status", "finished") == "error":
        reason = f"the prior exploration failed: {_describe(prior_fut.exception())}"
    elif isinstance(exc, KilledWorker):
        reason = f"its worker died every time it ran ({_describe(exc)})"
    else:
        reason = _describe(exc)
    return TrialResult(error_row(trial, reason))


def _describe(exc: BaseException | None) -> str:
    from distributed import KilledWorker

    if isinstance(exc, KilledWorker):
        return "KilledWorker: the worker running it died more often than allowed"
    text = str(exc).splitlines()[0] if exc is not None and str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
