"""The Zenoh runner: one OS process per service, lockstep over Zenoh.

Control plane, all under the run namespace `vmnav/<run_id>/` in `@` chunks that no data
subscription matches:

* `@ctl/manifest`  queryable of the launcher: the run's context (config, seed, services, ...)
* `@live/<name>`   liveliness token of each process, declared once its subscribers exist
* `@ready/<name>`  liveliness token declared once the process has seen every other `@live` token,
                   so every publisher knows every subscriber before the first tick
* `@ctl/tick`      the barrier: tick time, the services that step, and how many messages each
                   (publisher, topic) has sent so far
* `@ctl/done/<name>` a service finished its step: its running counts (or the error it hit)
* `@ctl/stop`      the run is over

Data samples carry (stamp, seq, publisher) as their attachment. Callbacks only hand samples to a
queue; all work happens on the process's main thread.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from vmnav.shared import topics
from vmnav.shared.bus import (
    Counts,
    Envelope,
    Inbox,
    Sequencer,
    close_service,
    decode_batch,
    encode_batch,
)
from vmnav.shared.errors import RunError, VmnavError
from vmnav.shared.lockstep import (
    WATCHED,
    Phases,
    RunResult,
    TickCallback,
    check_outputs,
    drive,
)
from vmnav.shared.netcheck import check_zenoh_config
from vmnav.shared.wiring import RunContext, Schedule, build, spec

COORDINATOR = "coordinator"
POLL_S = 0.2
_BLOCK = zenoh.CongestionControl.BLOCK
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


def _json_payload(sample: Any) -> dict[str, Any]:
    return json.loads(sample.payload.to_bytes())


def _encode_counts(counts: Counts) -> list[list[Any]]:
    return [[p, t, n] for (p, t), n in sorted(counts.items())]


def _decode_counts(rows: list[list[Any]]) -> Counts:
    return {(p, t): n for p, t, n in rows}


# ---------------------------------------------------------------------------------------------
# Launcher side


class ZenohBackend:
    """The coordinator's half of the barrier: publishes ticks, gathers done messages, notices
    services that die."""

    def __init__(
        self,
        session: zenoh.Session,
        ctx: RunContext,
        procs: dict[str, subprocess.Popen[bytes]],
        logs: dict[str, Path],
    ) -> None:
        self.session, self.ctx, self.procs, self.logs = session, ctx, procs, logs
        ns = ctx.run_id
        self.events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._tick = session.declare_publisher(
            topics.control_key(ns, "ctl/tick"), congestion_control=_BLOCK, express=True
        )
        self._stop = session.declare_publisher(
            topics.control_key(ns, "ctl/stop"), congestion_control=_BLOCK, express=True
        )
        self._keep = [
            session.declare_subscriber(
                topics.control_key(ns, "ctl/done/*"), lambda s: self.events.put(("done", s))
            ),
            session.liveliness().declare_subscriber(
                topics.control_key(ns, "live/*"), lambda s: self.events.put(("live", s)),
                history=True,
            ),
            session.liveliness().declare_subscriber(
                topics.control_key(ns, "ready/*"), lambda s: self.events.put(("ready", s)),
                history=True,
            ),
        ]
        self._keep += [
            session.declare_subscriber(
                topics.key(ns, t), lambda s, t=t: self.events.put(("data", (t, s)))
            )
            for t in WATCHED
        ]
        self._token = session.liveliness().declare_token(topics.control_key(ns, "live/" +
                                                                           COORDINATOR))
        self.watch = Inbox(COORDINATOR, WATCHED)
        self.sinks = {n for n in ctx.services if spec(n).sink}
        self.tick_no = 0
        self.counts: Counts = {}
        self.live: set[str] = set()
        self.ready: set[str] = set()
        self.t_ns = 0

    # -- events

    def _handle(self, kind: str, item: Any) -> dict[str, Any] | None:
        if kind == "data":
            topic, s = item
            att = s.attachment.to_bytes() if s.attachment is not None else b""
            for env in decode_batch(topic, s.payload.to_bytes(), att):
                self.watch.put(env)
            return None
        if kind == "done":
            return _json_payload(item)
        name = str(item.key_expr).rsplit("/", 1)[-1]
        group = self.live if kind == "live" else self.ready
        if item.kind == zenoh.SampleKind.PUT:
            group.add(name)
        else:
            group.discard(name)
            if kind == "live" and name in self.ctx.services:
                raise RunError(self._death_message(name))
        return None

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

    def _next(self, deadline: float, waiting_for: str) -> tuple[str, Any]:
        while True:
            try:
                return self.events.get(timeout=POLL_S)
            except queue.Empty:
                self._check_procs()
                if time.monotonic() > deadline:
                    raise RunError(
                        f"run stalled: no progress for {self.ctx.config.run.stall_timeout_s:.0f} "
                        f"s while waiting for {waiting_for}"
                    ) from None

    def wait_ready(self) -> None:
        deadline = time.monotonic() + self.ctx.config.run.startup_timeout_s
        want = set(self.ctx.services)
        while not want <= self.ready:
            try:
                kind, item = self.events.get(timeout=POLL_S)
            except queue.Empty:
                self._check_procs()
                if time.monotonic() > deadline:
                    missing = ", ".join(sorted(want - self.ready))
                    raise RunError(
                        f"services did not come up within "
                        f"{self.ctx.config.run.startup_timeout_s:.0f} s: {missing}"
                    ) from None
                continue
            self._handle(kind, item)

    # -- the barrier

    def step_tick(self, phases: Phases, t_ns: int) -> list[Envelope]:
        """One tick: a single broadcast carries the counts so far; each later phase starts when
        it holds the done messages (and so the counts) of the phases before it, without a round
        trip through the coordinator."""
        self.t_ns = t_ns
        self.tick_no += 1  # the flush repeats the last tick's time: ticks are told apart by number
        tick = {"tick": self.tick_no, "t_ns": t_ns, "phases": [list(p) for p in phases],
                "expect": _encode_counts(self.counts)}
        self._tick.put(json.dumps(tick).encode())
        pending = {name for names in phases for name in names}
        if len(phases) > 1:
            # services that publish nothing (the recorder) never hold up a tick: their inboxes
            # are fixed by the counts all the same; the final flush waits for them
            pending -= self.sinks
        stall = self.ctx.config.run.stall_timeout_s
        deadline = time.monotonic() + stall
        while pending:
            kind, item = self._next(deadline, "services " + ", ".join(sorted(pending)))
            done = self._handle(kind, item)
            if done is None or done["tick"] != self.tick_no or done["name"] not in pending:
                continue
            if done.get("error"):
                raise RunError(
                    f"service {done['name']} failed at t={t_ns / 1e9:.1f} s: {done['error']}"
                )
            pending.discard(done["name"])
            self.counts.update(_decode_counts(done["counts"]))
            deadline = time.monotonic() + stall
        while self.watch.missing(self.counts):
            self._handle(*self._next(deadline, "mission status"))
        return self.watch.take(self.counts)

    def stop(self) -> None:
        self._stop.put(b"{}")

    def close(self) -> None:
        pass


def run_zenoh(
    ctx: RunContext,
    on_tick: TickCallback | None = None,
    log_dir: Path | None = None,
    spawn: bool = True,
) -> RunResult:
    """Run every service of `ctx` as its own process, lockstep over Zenoh.

    By default the launcher hosts a router-mode session on a free loopback port and starts each
    service with `vmnav service NAME`. With `spawn=False` it only coordinates: the services are
    started elsewhere (containers, other machines) and join through `ctx.config.zenoh`.
    """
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
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: dict[str, Path] = {}
    backend = None
    try:
        backend = ZenohBackend(session, ctx, procs, logs)
        if spawn:
            base = ctx.recording.parent if ctx.recording else Path("recordings")
            log_dir = log_dir or base / ".logs" / ctx.run_id  # beside the run's recording
            log_dir.mkdir(parents=True, exist_ok=True)
            for name in ctx.services:
                logs[name] = log_dir / f"{name}.log"
                procs[name] = _spawn(name, ctx, endpoint, logs[name])
        backend.wait_ready()
        schedule = Schedule.of(ctx.services)
        return drive(backend, schedule, ctx.config.run.tick_ns,
                     round(ctx.config.run.max_sim_time_s * 1e9), on_tick)
    finally:
        if backend is not None:
            backend.stop()
        _reap(procs)
        queryable.undeclare()
        session.close()


def _spawn(name: str, ctx: RunContext, endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "vmnav.cli", "service", name, "--namespace", ctx.run_id,
           "--connect", endpoint]
    if ctx.config.zenoh.config_file:
        cmd += ["--zenoh-config", str(ctx.config.zenoh.config_file)]
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")  # deterministic, and faster on 2 cores (k-means, BLAS)
    # A service's session needs few Zenoh threads; the default pools, one set per process,
    # cost context switches when six processes share two cores (see `vmnav bench bus`).
    env.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
    with open(log, "wb") as out:
        # own session: a Ctrl-C at the terminal reaches the launcher, which stops the run in order
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)


def _reap(procs: dict[str, subprocess.Popen[bytes]], timeout_s: float = 30.0) -> None:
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


# ---------------------------------------------------------------------------------------------
# Service side: `vmnav service NAME`


class _Stop(Exception):
    pass


def fetch_manifest(session: zenoh.Session, namespace: str, timeout_s: float) -> RunContext:
    deadline = time.monotonic() + timeout_s
    key = topics.control_key(namespace, "ctl/manifest")
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None:
                return RunContext.from_json(reply.ok.payload.to_bytes())
        time.sleep(0.1)
    raise RunError(
        f"no run {namespace!r} answered within {timeout_s:.0f} s: is its launcher running and "
        "reachable through the Zenoh config?"
    )


def serve(
    name: str,
    namespace: str,
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    manifest_timeout_s: float = 60.0,
) -> int:
    """Run one service of run `namespace` until the run stops. Returns the exit code."""
    stop_flag = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop_flag.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    session = open_session(session_config("peer", ["tcp/127.0.0.1:0"], connect, config_file))
    service = None
    try:
        ctx = fetch_manifest(session, namespace, manifest_timeout_s)
        if name not in ctx.services:
            raise RunError(f"run {namespace!r} has no service {name!r} (it has "
                           f"{', '.join(ctx.services)})")
        service = build(name, ctx)
        _Worker(session, ctx, service, stop_flag).loop()
        return 0
    except _Stop:
        return 0
    finally:
        if service is not None:
            close_service(service)
        session.close()


def _earlier_services(ctx: RunContext, name: str) -> list[str]:
    """Services of the phases before `name`'s: their done messages start `name`'s step."""
    phases = Schedule.of(ctx.services).phases
    mine = next((i for i, names in enumerate(phases) if name in names), 0)
    return [n for names in phases[:mine] for n in names]


class _Worker:
    def __init__(self, session: zenoh.Session, ctx: RunContext, service: Any,
                 stop_flag: threading.Event) -> None:
        self.session, self.ctx, self.service, self.stop_flag = session, ctx, service, stop_flag
        ns = ctx.run_id
        self.q: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.inbox = Inbox(service.name, service.inputs)
        self.sequencer = Sequencer(service.name)
        prefix = f"vmnav/{ns}/"
        self._subs = [
            session.declare_subscriber(topics.key(ns, pattern), lambda s: self.q.put(("data", s)))
            for pattern in service.inputs
        ]
        self._subs += [
            session.declare_subscriber(topics.control_key(ns, "ctl/tick"),
                                       lambda s: self.q.put(("tick", s))),
            session.declare_subscriber(topics.control_key(ns, "ctl/stop"),
                                       lambda s: self.q.put(("stop", s))),
            *[session.declare_subscriber(topics.control_key(ns, f"ctl/done/{name}"),
                                         lambda s: self.q.put(("done", s)))
              for name in _earlier_services(ctx, service.name)],
            session.liveliness().declare_subscriber(
                topics.control_key(ns, "live/*"), lambda s: self.q.put(("live", s)), history=True
            ),
        ]
        self.prefix_len = len(prefix)
        self.pubs = {
            t: session.declare_publisher(
                topics.key(ns, t), congestion_control=_BLOCK, express=True
            )
            for t in service.outputs
        }
        self.done_pub = session.declare_publisher(
            topics.control_key(ns, f"ctl/done/{service.name}"),
            congestion_control=_BLOCK, express=True,
        )
        self.dones: dict[tuple[str, int], dict[str, Any]] = {}
        self.ticks: deque[dict[str, Any]] = deque()
        self.live: set[str] = set()
        self._tokens = [session.liveliness().declare_token(
            topics.control_key(ns, f"live/{service.name}"))]
        self.ready = False

    def _get(self) -> tuple[str, Any]:
        while True:
            if self.stop_flag.is_set():
                raise _Stop
            try:
                return self.q.get(timeout=POLL_S)
            except queue.Empty:
                continue

    def _handle(self, kind: str, s: Any) -> None:
        if kind == "data":
            topic = str(s.key_expr)[self.prefix_len :]
            att = s.attachment.to_bytes() if s.attachment is not None else b""
            for env in decode_batch(topic, s.payload.to_bytes(), att):
                if self.inbox.accepts(env.topic, env.publisher):
                    self.inbox.put(env)
        elif kind == "live":
            peer = str(s.key_expr).rsplit("/", 1)[-1]
            if s.kind == zenoh.SampleKind.PUT:
                self.live.add(peer)
                want = set(self.ctx.services) | {COORDINATOR}
                if not self.ready and want <= self.live:
                    # every peer's subscriptions reached us before its token: safe to publish
                    self._tokens.append(self.session.liveliness().declare_token(
                        topics.control_key(self.ctx.run_id, f"ready/{self.service.name}")))
                    self.ready = True
            elif peer == COORDINATOR:
                raise RunError("the run's launcher went away")
        elif kind == "stop":
            raise _Stop
        elif kind == "tick":  # kept in order: a tick may arrive while an earlier one waits
            self.ticks.append(_json_payload(s))
        elif kind == "done":
            done = _json_payload(s)
            self.dones[(done["name"], done["tick"])] = done

    def loop(self) -> None:
        while True:
            while not self.ticks:
                self._handle(*self._get())
            tick = self.ticks.popleft()
            t_ns, phases, number = tick["t_ns"], tick["phases"], tick["tick"]
            mine = [i for i, names in enumerate(phases) if self.service.name in names]
            if not mine:
                continue
            expected = _decode_counts(tick["expect"])
            for earlier in phases[: mine[0]]:  # the phases before ours, this same tick
                for name in earlier:
                    while (name, number) not in self.dones:
                        self._handle(*self._get())
                    expected.update(_decode_counts(self.dones.pop((name, number))["counts"]))
            while self.inbox.missing(expected):
                self._handle(*self._get())
            t_ns = tick["t_ns"]
            try:
                outs = self.service.step(t_ns, self.inbox.take(expected))
                check_outputs(self.service, t_ns, outs)
            except Exception as exc:
                msg = str(exc) if isinstance(exc, VmnavError) else traceback.format_exc(limit=6)
                print(msg, file=sys.stderr, flush=True)
                self.done_pub.put(json.dumps({"name": self.service.name, "t_ns": t_ns,
                                              "tick": number,
                                              "error": msg.strip().splitlines()[-1]}).encode())
                raise
            by_topic: dict[str, list[Envelope]] = {}
            for env in self.sequencer.stamp(outs):
                by_topic.setdefault(env.topic, []).append(env)
            for topic, envs in by_topic.items():
                payload, attachment = encode_batch(envs)
                self.pubs[topic].put(payload, attachment=attachment)
            done = {"name": self.service.name, "t_ns": t_ns, "tick": number,
                    "counts": [[self.service.name, t, n] for t, n in self.sequencer.counts.items()]}
            self.done_pub.put(json.dumps(done).encode())
