"""The Zenoh runner: one OS process per service, lockstep over Zenoh.

Control plane, all under the run namespace `vmnav/<run_id>/` in `@` chunks that no data
subscription matches:

* `@ctl/manifest`  queryable of the launcher: the run's context (config, seed, services, ...)
* `@live/<name>`   liveliness token of each process, declared once its subscribers exist
* `@ready/<name>`  liveliness token declared once the process has seen every other `@live` token,
                   so every publisher knows every subscriber before the first tick
* `@ctl/start`     the launcher saw every `@ready` token: tick 0 may begin
* `@ctl/done/<name>` a service finished a tick: its running counts per topic, and flags (or the
                   error it hit). These are the barrier: the services clock themselves from
                   each other's done messages (`_Worker`); the launcher only watches them
* `@ctl/stop`      the run is over

Data samples carry (stamp, seq, publisher) as their attachment. Callbacks only hand samples to a
queue; all work happens on the process's main thread.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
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
    encode_batch,
    wants,
)
from vmnav.shared.errors import RunError, VmnavError
from vmnav.shared.lockstep import (
    RunResult,
    TickCallback,
    check_outputs,
    ends_after,
    frozen_heap,
)
from vmnav.shared.messages import MissionStatus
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


def _put(publisher: zenoh.Publisher, payload: bytes, attachment: bytes) -> None:
    publisher.put(payload, attachment=attachment)


def _done_counts(done: dict[str, Any]) -> Counts:
    return {(done["name"], t): n for t, n in done["counts"].items()}


def _callback(q: queue.SimpleQueue[tuple[str, Any]], kind: str) -> zenoh.handlers.Callback[Any]:
    """A subscriber callback that only queues the sample, run on Zenoh's own thread: the default
    (`indirect`) starts one more Python thread per subscriber, and a context switch per sample."""
    return zenoh.handlers.Callback(lambda s: q.put((kind, s)), indirect=False)


def _last_chunk(sample: Any) -> str:
    return str(sample.key_expr).rsplit("/", 1)[-1]


# ---------------------------------------------------------------------------------------------
# Launcher side


class ZenohBackend:
    """The launcher's part: starts the run, then only watches it. The ticks are clocked by the
    services themselves (see `_Worker`); the launcher follows the done messages of the clock
    master and of the mission-status publishers to report progress and status, and notices
    services that fail, die or stall."""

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
        self._start = session.declare_publisher(
            topics.control_key(ns, "ctl/start"), congestion_control=_BLOCK, express=True
        )
        self._stop = session.declare_publisher(
            topics.control_key(ns, "ctl/stop"), congestion_control=_BLOCK, express=True
        )
        live = session.liveliness()
        self._keep = [
            session.declare_subscriber(topics.control_key(ns, "ctl/done/*"),
                                       _callback(self.events, "done")),
            live.declare_subscriber(topics.control_key(ns, "live/*"),
                                    _callback(self.events, "live"), history=True),
            live.declare_subscriber(topics.control_key(ns, "ready/*"),
                                    _callback(self.events, "ready"), history=True),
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
            done = _json_payload(item)
            if done.get("error"):
                t = done["tick"] * self.ctx.config.run.tick_ns / 1e9
                raise RunError(f"service {done['name']} failed at t={t:.1f} s: {done['error']}")
            self.dones[(done["name"], done["tick"])] = done
            self.deadline = time.monotonic() + self.ctx.config.run.stall_timeout_s
            return
        name = _last_chunk(item)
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
              stalled: Callable[[], str] | None = None) -> None:
        """Handle events until `until()`; past the deadline, a run that made no progress stops
        with a message naming what it waited for."""
        while not until():
            try:
                self._handle(*self.events.get(timeout=POLL_S))
            except queue.Empty:
                self._check_procs()
                if time.monotonic() > self.deadline:
                    raise RunError(stalled() if stalled else (
                        f"run stalled: no progress for {self.ctx.config.run.stall_timeout_s:.0f} "
                        f"s while waiting for {waiting_for()}")) from None

    def wait_ready(self) -> None:
        limit = self.ctx.config.run.startup_timeout_s
        self.deadline = time.monotonic() + limit
        want = set(self.ctx.services)
        self._wait(lambda: want <= self.ready, str, lambda: (
            f"services did not come up within {limit:.0f} s: "
            + ", ".join(sorted(want - self.ready))))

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
    service with `vmnav service NAME`. With `spawn=False` it only coordinates: the services are
    started elsewhere (containers, other machines) and join through `ctx.config.zenoh`.
    """
    zcfg = ctx.config.zenoh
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
        with frozen_heap():
            return backend.run(on_tick)
    finally:
        if backend is not None:
            backend.stop()
        _reap(procs)
        queryable.undeclare()
        session.close()


def _spawn(name: str, ctx: RunContext, endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    # `vmnav service` without the CLI's own imports (typer, rich): half a second less per process
    cmd = [sys.executable, "-m", "vmnav.shared.zenoh_runner", "service", name, "--namespace",
           ctx.run_id, "--connect", endpoint]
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
        with frozen_heap():
            _Worker(session, ctx, service, stop_flag).loop()
        return 0
    except _Stop:
        return 0
    finally:
        if service is not None:
            close_service(service)
        session.close()


class _Worker:
    """One service's half of the self-clocked barrier. Tick k of service X starts when X holds
    the step of tick k of every service in an earlier phase, and of tick k-1 of every other
    service whose outputs X consumes: each step sample carries its publisher's counts, which say
    exactly which messages X takes, so X steps on the same inbox as in process, and no
    coordinator sits between two ticks. The clock master also waits for the status publishers,
    applies `ends_after` to the tick before, and either steps or announces the end; the
    flushing services then step once more.

    A step travels as one sample (`@step/<name>`, see `encode_step`) to the services that
    consume it; on the data topics' own keys only when something else (`vmnav record`, a
    bridge) subscribes to them. The launcher hears a done message at tick 0 from everybody, and
    after that only from the clock master and the mission-status publishers; a queryable
    tells it how far this service got, when it asks."""

    def __init__(self, session: zenoh.Session, ctx: RunContext, service: Any,
                 stop_flag: threading.Event) -> None:
        self.session, self.ctx, self.service, self.stop_flag = session, ctx, service, stop_flag
        ns, me = ctx.run_id, service.name
        schedule = Schedule.of(ctx.services)
        self.order = [n for names in schedule.phases for n in names]  # the in-process order
        self.clock = schedule.phases[0][0]
        self.flushes = me in schedule.flush
        self.reports = me == self.clock or topics.STATUS in service.outputs
        self.publishes = not spec(me).sink
        # whose steps matter to us; narrowed as first steps tell their outputs
        self.listen = frozenset(n for n in ctx.services if n != me and not spec(n).sink)
        self.q: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.inbox = Inbox(me, service.inputs)
        self.sequencer = Sequencer(me)
        for topic in service.outputs:
            self.sequencer.counts[topic] = 0
        q = self.q
        live = session.liveliness()
        self._progress_key = topics.control_key(ns, f"ctl/progress/{me}")
        self._subs = [
            session.declare_subscriber(topics.control_key(ns, "ctl/start"),
                                       _callback(q, "start")),
            session.declare_subscriber(topics.control_key(ns, "ctl/stop"), _callback(q, "stop")),
            live.declare_subscriber(topics.control_key(ns, "live/*"), _callback(q, "live"),
                                    history=True),
            session.declare_queryable(self._progress_key,
                                      zenoh.handlers.Callback(self._progress, indirect=False)),
        ]
        # one subscriber per service we may wait for, undeclared once we know we need not
        self._step_subs = {
            n: session.declare_subscriber(topics.control_key(ns, f"step/{n}"),
                                          _callback(q, "step"))
            for n in self.listen
        }
        self.step_pub = session.declare_publisher(
            topics.control_key(ns, f"step/{me}"), congestion_control=_BLOCK, express=True)
        self.done_pub = session.declare_publisher(
            topics.control_key(ns, f"ctl/done/{me}"), congestion_control=_BLOCK, express=True)
        self.pubs = {  # the data topics, for whoever listens outside the run
            t: session.declare_publisher(topics.key(ns, t), congestion_control=_BLOCK,
                                         express=True)
            for t in service.outputs
        }
        self.dones: dict[tuple[str, int], dict[str, Any]] = {}
        self.counts: Counts = {}
        self.started = False
        self.tick = -1  # the last tick stepped
        self.last_status: bool | None = None  # the clock master's own, in the tick just stepped
        self.live: set[str] = set()
        self._tokens = [live.declare_token(topics.control_key(ns, f"live/{me}"))]
        self.ready = False

    def _progress(self, query: zenoh.Query) -> None:  # on Zenoh's thread
        with query:  # on our own key: replies to a wildcard query are told apart by key
            query.reply(self._progress_key, json.dumps({"name": self.service.name,
                                                        "tick": self.tick}).encode())

    def _get(self) -> tuple[str, Any]:
        while True:
            if self.stop_flag.is_set():
                raise _Stop
            try:
                return self.q.get(timeout=POLL_S)
            except queue.Empty:
                continue

    def _handle(self, kind: str, s: Any) -> None:
        if kind == "step":
            att = s.attachment.to_bytes() if s.attachment is not None else b""
            done, envs = decode_step(s.payload.to_bytes(), att)
            for env in envs:
                if self.inbox.accepts(env.topic, env.publisher):
                    self.inbox.put(env)
            self.dones[(done["name"], done["tick"])] = done
            if done["tick"] == 0:
                self._learn(done["name"], tuple(done["counts"]))
        elif kind == "live":
            peer = _last_chunk(s)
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
        elif kind == "start":
            self.started = True

    def _learn(self, name: str, outputs: tuple[str, ...]) -> None:
        """A service's first step lists its outputs: stop waiting for it if we consume none of
        them (and, for the clock master, it publishes no mission status)."""
        status = self.service.name == self.clock and topics.STATUS in outputs
        consumed = any(wants(self.service.inputs, t) for t in outputs)
        if name != self.clock and not status and not consumed:
            self.listen = self.listen - {name}
            self._step_subs.pop(name).undeclare()

    def _done(self, name: str, tick: int) -> dict[str, Any]:
        while (name, tick) not in self.dones:
            self._handle(*self._get())
        done = self.dones.pop((name, tick))
        self.counts.update(_done_counts(done))
        return done

    def _await_tick(self, k: int) -> str | None:
        """Gather what tick k needs; None when it runs, else why the run ended before it."""
        if self.service.name != self.clock:
            end = self._done(self.clock, k).get("end")
            for name in self.order[1:] if k > 0 else ():  # our sources, the tick before
                if name in self.listen:
                    self._done(name, k - 1)
            return end  # the run ended: the flush steps on the last tick's done messages
        if k == 0:
            return None
        terminal = self.last_status
        for name in self.order[1:]:
            if name in self.listen:
                flag = self._done(name, k - 1).get("status")
                terminal = flag if flag is not None else terminal
        return ends_after(terminal, (k - 1) * self.ctx.config.run.tick_ns,
                          round(self.ctx.config.run.max_sim_time_s * 1e9))

    def loop(self) -> None:
        me = self.service.name
        while not self.started:
            self._handle(*self._get())
        k = 0
        while True:
            end = self._await_tick(k)
            if end is not None:
                if me == self.clock:
                    done = encode_done(me, k, dict(self.sequencer.counts), end=end)
                    _put(self.step_pub, *encode_step(done, []))
                    self.done_pub.put(done)
                elif self.flushes:
                    self._step(k, (k - 1) * self.ctx.config.run.tick_ns, flush=True)
                break
            self._step(k, k * self.ctx.config.run.tick_ns)
            k += 1
        while True:  # until the launcher stops the run
            self._handle(*self._get())

    def _step(self, k: int, t_ns: int, flush: bool = False) -> None:
        me = self.service.name
        while self.inbox.missing(self.counts):
            self._handle(*self._get())
        try:
            outs = self.service.step(t_ns, self.inbox.take(self.counts))
            check_outputs(self.service, t_ns, outs)
        except Exception as exc:
            msg = str(exc) if isinstance(exc, VmnavError) else traceback.format_exc(limit=6)
            print(msg, file=sys.stderr, flush=True)
            self.done_pub.put(encode_done(me, k, dict(self.sequencer.counts),
                                          error=msg.strip().splitlines()[-1]))
            raise
        envs = self.sequencer.stamp(outs)
        flags: dict[str, Any] = {"flush": True} if flush else {}
        statuses = [e for e in envs if e.topic == topics.STATUS]
        if statuses:
            flags["status"] = statuses[-1].decode().terminal
            flags["statuses"] = [[e.stamp_ns, e.seq, base64.b64encode(e.payload).decode()]
                                 for e in statuses]
        if me == self.clock:
            self.last_status = flags.get("status")
        done = encode_done(me, k, dict(self.sequencer.counts), **flags)
        if self.publishes:
            _put(self.step_pub, *encode_step(done, envs))
        self.tick = k
        if self.reports or k == 0 or flush:
            self.done_pub.put(done)
        by_topic: dict[str, list[Envelope]] = {}
        for env in envs:
            by_topic.setdefault(env.topic, []).append(env)
        for topic, batch in by_topic.items():
            pub = self.pubs[topic]
            if pub.matching_status.matching:
                _put(pub, *encode_batch(batch))


def service_main(argv: Sequence[str]) -> int:
    """`python -m vmnav.shared.zenoh_runner service NAME --namespace RUN [--connect EP]
    [--zenoh-config F]`: what a launcher starts for each service, as `vmnav service` does."""
    import argparse

    parser = argparse.ArgumentParser(prog="vmnav service")
    parser.add_argument("command", choices=["service"])
    parser.add_argument("name")
    parser.add_argument("--namespace", required=True)
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--zenoh-config", type=Path)
    args = parser.parse_args(argv)
    try:
        spec(args.name)  # an unknown service is a clear error before any network work
        return serve(args.name, args.namespace, args.connect, args.zenoh_config)
    except VmnavError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    from vmnav.shared.zenoh_runner import service_main as main  # the module, not this copy

    sys.exit(main(sys.argv[1:]))
