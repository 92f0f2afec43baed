"""The Zenoh runner: one OS process per service, lockstep over Zenoh. This module is the launcher
and the protocol; a service's side is shared/zenoh_service.py.

Control plane, all under the run namespace `vmnav/<run_id>/` in `@` chunks that no data
subscription matches:

* `@ctl/manifest`  queryable of the launcher: the run's context (config, seed, services, ...)
* `@live/<name>`   liveliness token of each process, declared once its subscribers exist
* `@ready/<name>`  liveliness token declared once the process has seen every other `@live` token,
                   so every publisher knows every subscriber before the first tick
* `@ctl/start`     the launcher saw every `@ready` token: tick 0 may begin
* `@step/<name>`   one sample per step of a service: its outputs and its done message (the
                   running counts per topic, and flags). These are the barrier: the services
                   clock themselves from the steps of the services they consume (no
                   coordinator between two ticks)
* `@ctl/done/<name>` the done message alone, for the launcher: from every service at tick 0, then
                   from the clock master and the mission-status publishers, at the flush, and on
                   an error
* `@ctl/progress/<name>` queryable of each service: the last tick it stepped (asked on a stall)
* `@ctl/stop`      the run is over

The data topics' own keys (`vmnav/<run_id>/<topic>`, batches with (stamp, seq, publisher) as
their attachment) carry a step's outputs only while something outside the run subscribes to them.
Callbacks only hand samples to a queue; all work happens on the process's main thread.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from vmnav.shared import topics
from vmnav.shared.bus import (
    Counts,
    Envelope,
)
from vmnav.shared.errors import RunError, StartupError
from vmnav.shared.forked import ForkedService, start_server, stop_server
from vmnav.shared.lockstep import (
    RunResult,
    TickCallback,
    frozen_heap,
)
from vmnav.shared.messages import MissionStatus
from vmnav.shared.netcheck import check_zenoh_config
from vmnav.shared.wiring import SERVICES, RunContext, Schedule, spec

if TYPE_CHECKING:
    from vmnav.shared.config import VmnavConfig

ServiceProcess = subprocess.Popen[bytes] | ForkedService  # a service the launcher started

COORDINATOR = "coordinator"
POLL_S = 0.2
BLOCK = zenoh.CongestionControl.BLOCK
ZENOH_RUNTIME = (
    "(app: (worker_threads: 1), acc: (worker_threads: 1), net: (worker_threads: 1),"
    " rx: (max_blocking_threads: 1), tx: (max_blocking_threads: 1))"
)


# ---------------------------------------------------------------------------------------------
# Sessions


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_config(
    mode: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
) -> zenoh.Config:
    """A Zenoh config: the user's file if given (TLS, auth, a remote router live there), else
    vmnav's default: listen on loopback only, multicast scouting off."""
    if config_file is not None:
        if not Path(config_file).is_file():
            raise RunError(f"Zenoh config file {config_file} does not exist")
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own ZError
            raise RunError(f"Zenoh config file {config_file} is invalid: {exc}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise RunError(f"cannot open a Zenoh session: {exc}") from None


def json_payload(sample: Any) -> dict[str, Any]:
    return json.loads(sample.payload.to_bytes())


# ---------------------------------------------------------------------------------------------
# Done messages: the self-clocked barrier


def encode_done(name: str, tick: int, counts: dict[str, int], **flags: Any) -> bytes:
    """What a service says when it finished tick `tick`: `counts` are its messages sent so far
    per topic (every declared output, sent or not, so that the first says what it publishes).
    Flags: `status` (whether its last mission status this tick is terminal) and `statuses` (those
    messages: stamp, seq, base64 payload), `end` (the clock master: the run ended before this
    tick, and why), `flush`, `error`."""
    return json.dumps({"name": name, "tick": tick, "counts": counts, **flags}).encode()


def encode_step(done: bytes, envs: Sequence[Envelope]) -> tuple[bytes, bytes]:
    """`@step/<name>`: one sample per step of a service: its outputs (payloads concatenated)
    and, as the attachment, its done message followed by each output's topic, stamp, seq and
    length. A consumer gets the data and the barrier's counts of a step at once."""
    items = json.dumps([[e.topic, e.stamp_ns, e.seq, len(e.payload)] for e in envs]).encode()
    return b"".join(e.payload for e in envs), _LEN.pack(len(done)) + done + items


def decode_step(payload: bytes, attachment: bytes) -> tuple[dict[str, Any], list[Envelope]]:
    (n,) = _LEN.unpack_from(attachment)
    done = json.loads(attachment[_LEN.size : _LEN.size + n])
    publisher, pos, envs = done["name"], 0, []
    for topic, stamp_ns, seq, length in json.loads(attachment[_LEN.size + n :]):
        envs.append(Envelope(topic, stamp_ns, payload[pos : pos + length], publisher, seq))
        pos += length
    return done, envs


_LEN = struct.Struct("<I")


def put_sample(publisher: zenoh.Publisher, payload: bytes, attachment: bytes) -> None:
    publisher.put(payload, attachment=attachment)


def done_counts(done: dict[str, Any]) -> Counts:
    return {(done["name"], t): n for t, n in done["counts"].items()}


def queue_callback(q: queue.SimpleQueue[tuple[str, Any]],
                   kind: str) -> zenoh.handlers.Callback[Any]:
    """A subscriber callback that only queues the sample, run on Zenoh's own thread: the default
    (`indirect`) starts one more Python thread per subscriber, and a context switch per sample."""
    return zenoh.handlers.Callback(lambda s: q.put((kind, s)), indirect=False)


def last_chunk(sample: Any) -> str:
    return str(sample.key_expr).rsplit("/", 1)[-1]


# ---------------------------------------------------------------------------------------------
# Launcher side


class ZenohBackend:
    """The launcher's part: starts the run, then only watches it. The ticks are clocked by the
    services themselves (shared/zenoh_service.py); the launcher follows the done messages of
    the clock master and of the mission-status publishers to report progress and status, and
    notices services that fail, die or stall."""

    def __init__(
        self,
        session: zenoh.Session,
        ctx: RunContext,
        procs: dict[str, ServiceProcess],
        logs: dict[str, Path],
    ) -> None:
        self.session, self.ctx, self.procs, self.logs = session, ctx, procs, logs
        ns = ctx.run_id
        self.events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._start = session.declare_publisher(
            topics.control_key(ns, "ctl/start"), congestion_control=BLOCK, express=True
        )
        self._stop = session.declare_publisher(
            topics.control_key(ns, "ctl/stop"), congestion_control=BLOCK, express=True
        )
        live = session.liveliness()
        self._keep = [
            session.declare_subscriber(topics.control_key(ns, "ctl/done/*"),
                                       queue_callback(self.events, "done")),
            live.declare_subscriber(topics.control_key(ns, "live/*"),
                                    queue_callback(self.events, "live"), history=True),
            live.declare_subscriber(topics.control_key(ns, "ready/*"),
                                    queue_callback(self.events, "ready"), history=True),
        ]
        self._token = live.declare_token(topics.control_key(ns, "live/" + COORDINATOR))
        self.schedule = Schedule.of(ctx.services)
        self.clock = self.schedule.phases[0][0]
        self.dones: dict[tuple[str, int], dict[str, Any]] = {}
        self.live: set[str] = set()
        self.ready: set[str] = set()
        self.t_ns = 0
        self.deadline = 0.0

    # -- events

    def _handle(self, kind: str, item: Any) -> None:
        if kind == "done":
            done = json_payload(item)
            if done.get("error"):
                t = done["tick"] * self.ctx.config.run.tick_ns / 1e9
                raise RunError(f"service {done['name']} failed at t={t:.1f} s: {done['error']}")
            self.dones[(done["name"], done["tick"])] = done
            self.deadline = time.monotonic() + self.ctx.config.run.stall_timeout_s
            return
        name = last_chunk(item)
        group = self.live if kind == "live" else self.ready
        if item.kind == zenoh.SampleKind.PUT:
            group.add(name)
        else:
            group.discard(name)
            if kind == "live" and name in self.ctx.services:
                raise RunError(self._death_message(name))

    def _death_message(self, name: str) -> str:
        proc = self.procs.get(name)
        code = None
        if proc is not None:
            try:
                code = proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                code = None
        how = f"exited with code {code}" if code is not None else "stopped responding"
        log = self.logs.get(name)
        tail = ""
        if log is not None and log.exists():
            lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
            if lines:
                tail = f"; last log line: {lines[-1].strip()}"
        where = f" (log: {log})" if log is not None else ""
        return f"service {name} died at t={self.t_ns / 1e9:.1f} s: it {how}{tail}{where}"

    def _check_procs(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RunError(self._death_message(name))

    def _behind(self) -> str:
        """Whom a stalled run waits for: services that do not answer (frozen, or stuck in a
        step), else those furthest behind (the clock master when all are level: it steps
        first). Asked only when the run stalled."""
        ticks: dict[str, int] = {}
        key = topics.control_key(self.ctx.run_id, "ctl/progress/*")
        for reply in self.session.get(key, target=zenoh.QueryTarget.ALL, timeout=2.0):
            if reply.ok is not None:
                answer = json.loads(reply.ok.payload.to_bytes())
                ticks[answer["name"]] = answer["tick"]
        silent = [n for n in self.ctx.services if n not in ticks]
        working = {n: k for n, k in ticks.items() if not spec(n).sink}
        if silent or not working:
            names = silent
        else:
            low = min(working.values())
            names = [n for n, k in working.items() if k == low]
            names = names if len(names) < len(working) else [self.clock]
        return "services " + ", ".join(names)

    def _wait(self, until: Callable[[], bool], waiting_for: Callable[[], str],
              stalled: Callable[[], str] | None = None, hard: bool = False) -> None:
        """Handle events until `until()`; past the deadline, a run that made no progress stops
        with a message naming what it waited for (`hard`: past it whatever the events, as a
        start-up time limit is)."""
        while not until():
            try:
                self._handle(*self.events.get(timeout=POLL_S))
                late = hard and time.monotonic() > self.deadline and not until()
            except queue.Empty:
                self._check_procs()
                late = time.monotonic() > self.deadline
            if late:
                raise RunError(stalled() if stalled else (
                    f"run stalled: no progress for {self.ctx.config.run.stall_timeout_s:.0f} "
                    f"s while waiting for {waiting_for()}"))

    def wait_ready(self, limit_s: float | None = None) -> None:
        """Until every service is up (`run.startup_timeout_s`, or `limit_s`); StartupError when
        one died or the time passed."""
        limit = self.ctx.config.run.startup_timeout_s if limit_s is None else limit_s
        self.deadline = time.monotonic() + limit
        want = set(self.ctx.services)
        try:
            self._wait(lambda: want <= self.ready, str,
                       lambda: self._not_up(want - self.ready, limit), hard=True)
        except StartupError:
            raise
        except RunError as exc:
            raise StartupError(str(exc)) from None

    def _not_up(self, missing: set[str], limit: float) -> str:
        external = sorted(missing & set(self.ctx.config.zenoh.external))
        if external:
            return (f"{', '.join(external)} did not join within {limit:.0f} s (--external: "
                    "start it with vmnav service NAME, as the launcher said)")
        return f"services did not come up within {limit:.0f} s: " + ", ".join(sorted(missing))

    # -- watching the self-clocked run

    def run(self, on_tick: TickCallback | None = None) -> RunResult:
        """Start the ticks and follow them to the end. Every service reports its first tick
        (with its outputs); after that only the clock master and the services that publish
        the mission status report each tick, and the clock master's report says when the run
        ended."""
        tick_ns = self.ctx.config.run.tick_ns
        status: MissionStatus | None = None
        reporters: list[str] = list(self.ctx.services)  # at tick 0: everybody
        self.deadline = time.monotonic() + self.ctx.config.run.stall_timeout_s
        self._start.put(b"{}")
        k = 0
        try:
            while True:
                self._wait(lambda k=k: (self.clock, k) in self.dones, self._behind)
                end = self.dones[(self.clock, k)].get("end")
                if end:
                    break
                self.t_ns = k * tick_ns
                self._wait(lambda k=k, r=reporters: all((n, k) in self.dones for n in r),
                           self._behind)
                dones = [self.dones.pop((n, k)) for n in reporters]
                statuses = sorted((stamp, d["name"], seq, payload) for d in dones
                                  for stamp, seq, payload in d.get("statuses", ()))
                if statuses:
                    status = MissionStatus.decode(base64.b64decode(statuses[-1][3]))
                if k == 0:
                    reporters = [d["name"] for d in dones
                                 if d["name"] == self.clock or topics.STATUS in d["counts"]]
                if on_tick is not None:
                    on_tick(self.t_ns, status)
                k += 1
        except KeyboardInterrupt:
            return RunResult(self.t_ns, k, status, "interrupted")
        flush = self.schedule.flush
        self._wait(lambda: all((n, k) in self.dones for n in flush),
                   lambda: "the flush of " + ", ".join(flush))
        return RunResult(self.t_ns, k, status, end)

    def stop(self) -> None:
        self._stop.put(b"{}")


def run_zenoh(
    ctx: RunContext,
    on_tick: TickCallback | None = None,
    log_dir: Path | None = None,
    spawn: bool = True,
) -> RunResult:
    """Run every service of `ctx` as its own process, lockstep over Zenoh.

    By default the launcher hosts a router-mode session on a free loopback port and starts each
    service with `vmnav service NAME`, forked from the fork server (`zenoh.fork_server`). Forked
    services that do not all come up within `zenoh.fork_startup_timeout_s` are stopped, with
    the server, and the run starts again (a new router, the same run id) with a fresh
    interpreter per service; their logs stay beside the new ones as NAME.forked.log. With
    `spawn=False` it only coordinates: the services are started elsewhere (containers, other
    machines) and join through `ctx.config.zenoh`.
    """
    fork = spawn and ctx.config.zenoh.fork_server
    if fork and not ctx.config.zenoh.external:  # (services run elsewhere get their own time)
        logs: dict[str, Path] = {}
        try:
            return _run_once(ctx, on_tick, log_dir, spawn, logs, fork=True)
        except StartupError as exc:
            stop_server()
            for log in logs.values():
                if log.exists():
                    log.replace(log.with_suffix(".forked.log"))
            print(f"vmnav: the forked services did not come up ({exc}); starting them as "
                  "fresh interpreters", file=sys.stderr, flush=True)
        fork = False
    return _run_once(ctx, on_tick, log_dir, spawn, {}, fork=fork)


def _run_once(ctx: RunContext, on_tick: TickCallback | None, log_dir: Path | None, spawn: bool,
              logs: dict[str, Path], fork: bool) -> RunResult:
    """`run_zenoh` once: the services forked (`fork`) or as fresh interpreters; `logs` gets the
    log of each service started."""
    zcfg = ctx.config.zenoh
    check_zenoh_config(zcfg)  # an endpoint or config file that cannot work fails here, at once
    if zcfg.router_endpoint or zcfg.config_file:
        connect = [zcfg.router_endpoint] if zcfg.router_endpoint else []
        session = open_session(session_config("peer", [zcfg.listen_endpoint], connect,
                                              zcfg.config_file))
        endpoint = zcfg.router_endpoint
    else:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        session = open_session(session_config("router", [endpoint]))
    manifest = ctx.to_json().encode()

    def answer(query: zenoh.Query) -> None:
        with query:  # finalize the query whatever happens
            query.reply(query.key_expr, manifest)

    queryable = session.declare_queryable(topics.control_key(ctx.run_id, "ctl/manifest"), answer)
    procs: dict[str, ServiceProcess] = {}
    backend = None
    try:
        backend = ZenohBackend(session, ctx, procs, logs)
        if spawn:
            base = ctx.recording.parent if ctx.recording else Path("recordings")
            log_dir = log_dir or base / ".logs" / ctx.run_id  # beside the run's recording
            log_dir.mkdir(parents=True, exist_ok=True)
            for name in ctx.services:
                if name not in zcfg.external:
                    logs[name] = log_dir / f"{name}.log"
                    procs[name] = _spawn(name, ctx, endpoint, logs[name], fork)
        for name in zcfg.external:
            print(f"waiting for {name} to join (up to {ctx.config.run.startup_timeout_s:g} s): "
                  f"run `{join_command(name, ctx, endpoint)}`", file=sys.stderr, flush=True)
        backend.wait_ready(zcfg.fork_startup_timeout_s if fork and not zcfg.external else None)
        with frozen_heap():
            return backend.run(on_tick)
    finally:
        if backend is not None:
            backend.stop()
        _reap(procs)
        queryable.undeclare()
        session.close()


def join_command(name: str, ctx: RunContext, endpoint: str | None) -> str:
    """The command that joins service `name` to the run from elsewhere (`--external NAME`)."""
    cmd = f"vmnav service {name} --namespace {ctx.run_id}"
    if endpoint:
        cmd += f" --connect {endpoint}"
    if ctx.config.zenoh.config_file:
        cmd += f" --zenoh-config {ctx.config.zenoh.config_file}"
    return cmd


def _service_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")  # deterministic, and faster on 2 cores (k-means, BLAS)
    # A service's session needs few Zenoh threads; the default pools, one set per process,
    # cost context switches when six processes share two cores (see `vmnav bench bus`).
    env.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
    return env


def _preload(services: Sequence[str], config: VmnavConfig) -> list[str]:
    """What the fork server imports: the built-in services' modules (swapped ones are not: a
    child imports them itself, so an edited plugin is never stale). All of them, not only the
    part every service shares: marina goal-1 missions started in 5.1-5.2 s so, 5.8-5.9 s with
    the shared part only, 6.5-6.8 s as fresh interpreters (`vmnav bench mission`)."""
    return sorted({SERVICES[n].factory.partition(":")[0] for n in services
                   if n in SERVICES and n not in config.services})


def prestart(services: Sequence[str], config: VmnavConfig) -> None:
    """Start the fork server now, if this run will fork its services, so that its imports
    overlap the launcher's own preparation (it forks nothing until a service is spawned)."""
    if config.zenoh.fork_server:
        start_server(_preload(services, config), _service_env())


def _spawn(name: str, ctx: RunContext, endpoint: str, log: Path, fork: bool) -> ServiceProcess:
    # `vmnav service` without the CLI's own imports (typer, rich): half a second less per process
    argv = ["service", name, "--namespace", ctx.run_id, "--connect", endpoint]
    if ctx.config.zenoh.config_file:
        argv += ["--zenoh-config", str(ctx.config.zenoh.config_file)]
    env = _service_env()
    if fork:
        return ForkedService(argv, env, str(log), _preload(ctx.services, ctx.config))
    cmd = [sys.executable, "-m", "vmnav.shared.zenoh_service", *argv]
    with open(log, "wb") as out:
        # own session: a Ctrl-C at the terminal reaches the launcher, which stops the run in order
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)


def _reap(procs: dict[str, ServiceProcess], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    for proc in procs.values():
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.terminate()
    for proc in procs.values():
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
