"""The service side of a Zenoh run: `vmnav service NAME` joins run RUN, fetches its manifest,
builds the service and steps it in the self-clocked lockstep (the protocol: shared/zenoh_runner.py).

Callbacks only hand samples to a queue; all work happens on the process's main thread.
"""

from __future__ import annotations

import base64
import json
import queue
import signal
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from vmnav.shared import topics
from vmnav.shared.bus import Counts, Envelope, Inbox, Sequencer, close_service, encode_batch, wants
from vmnav.shared.errors import RunError, VmnavError
from vmnav.shared.lockstep import check_outputs, ends_after, frozen_heap
from vmnav.shared.wiring import RunContext, Schedule, build, spec
from vmnav.shared.zenoh_runner import (
    BLOCK,
    COORDINATOR,
    POLL_S,
    decode_step,
    done_counts,
    encode_done,
    encode_step,
    last_chunk,
    open_session,
    put_sample,
    queue_callback,
    session_config,
)

PUBLISH_MATCH_TIMEOUT_S = 10.0  # how long a watched run's service waits to be heard outside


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
                                       queue_callback(q, "start")),
            session.declare_subscriber(topics.control_key(ns, "ctl/stop"),
                                       queue_callback(q, "stop")),
            live.declare_subscriber(topics.control_key(ns, "live/*"), queue_callback(q, "live"),
                                    history=True),
            session.declare_queryable(self._progress_key,
                                      zenoh.handlers.Callback(self._progress, indirect=False)),
        ]
        # one subscriber per service we may wait for, undeclared once we know we need not
        self._step_subs = {
            n: session.declare_subscriber(topics.control_key(ns, f"step/{n}"),
                                          queue_callback(q, "step"))
            for n in self.listen
        }
        self.step_pub = session.declare_publisher(
            topics.control_key(ns, f"step/{me}"), congestion_control=BLOCK, express=True)
        self.done_pub = session.declare_publisher(
            topics.control_key(ns, f"ctl/done/{me}"), congestion_control=BLOCK, express=True)
        self.publish_all = ctx.config.zenoh.publish_data_topics
        self.pubs = {  # the data topics, for whoever listens outside the run
            t: session.declare_publisher(topics.key(ns, t), congestion_control=BLOCK,
                                         express=True)
            for t in service.outputs
        }
        if self.publish_all:
            # a watcher was there before the run: wait (wall time, a few ms) until Zenoh has
            # told this peer of its subscription, else the first tick's puts (the goal) go
            # nowhere. Payloads do not depend on it; only who hears them.
            deadline = time.monotonic() + PUBLISH_MATCH_TIMEOUT_S
            while (time.monotonic() < deadline
                   and not all(p.matching_status.matching for p in self.pubs.values())):
                time.sleep(0.01)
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
            peer = last_chunk(s)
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
        self.counts.update(done_counts(done))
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
                    put_sample(self.step_pub, *encode_step(done, []))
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
            put_sample(self.step_pub, *encode_step(done, envs))
        self.tick = k
        if self.reports or k == 0 or flush:
            self.done_pub.put(done)
        by_topic: dict[str, list[Envelope]] = {}
        for env in envs:
            by_topic.setdefault(env.topic, []).append(env)
        for topic, batch in by_topic.items():
            pub = self.pubs[topic]
            if self.publish_all or pub.matching_status.matching:
                put_sample(pub, *encode_batch(batch))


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
    from vmnav.shared.zenoh_service import service_main as main  # the module, not this copy

    sys.exit(main(sys.argv[1:]))
