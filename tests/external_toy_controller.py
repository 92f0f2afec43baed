"""A `toy-controller` that joins a Zenoh run by the wire protocol of docs/DESIGN.md ("Writing an
external service") and nothing else of vmnav's transport: raw Zenoh sessions, keys, liveliness
tokens, step and done messages written out here. Only its step, the control law, is vmnav's own
core (services/toy/controller.py), so that the run's payloads can equal the built-in one's.

    python tests/external_toy_controller.py RUN_ID ENDPOINT
"""

from __future__ import annotations

import base64
import json
import queue
import struct
import sys
import time
from collections import defaultdict
from typing import Any

import zenoh

from vmnav.services.toy.controller import ToyController
from vmnav.shared.bus import Envelope
from vmnav.shared.config import config_from_json

NAME = "toy-controller"
SINKS = {"recorder"}  # publish no steps (docs/DESIGN.md, "Shape")
BLOCK = zenoh.CongestionControl.BLOCK


class Stop(Exception):
    pass


def main(run_id: str, endpoint: str) -> int:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(cfg)

    def key(what: str) -> str:
        return f"vmnav/{run_id}/@{what}"

    # 1. join: the manifest
    manifest: dict[str, Any] | None = None
    deadline = time.monotonic() + 60
    while manifest is None and time.monotonic() < deadline:
        for reply in session.get(key("ctl/manifest"), timeout=1.0):
            if reply.ok is not None:
                manifest = json.loads(reply.ok.payload.to_bytes())
    assert manifest is not None, "no manifest"
    services = manifest["services"]
    clock = services[0]
    tick_ns = round(1e9 / manifest["config"]["run"]["tick_hz"])
    core = ToyController(NAME, config_from_json(json.dumps(manifest["config"])).toy)

    # 2. declare, then announce
    events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()

    def to_queue(kind: str) -> Any:
        return lambda sample: events.put((kind, sample))

    last_tick = -1

    def progress(query: Any) -> None:
        with query:
            query.reply(key(f"ctl/progress/{NAME}"),
                        json.dumps({"name": NAME, "tick": last_tick}).encode())

    keep = [
        session.declare_subscriber(key("ctl/start"), to_queue("start")),
        session.declare_subscriber(key("ctl/stop"), to_queue("stop")),
        session.liveliness().declare_subscriber(key("live/*"), to_queue("live"), history=True),
        session.declare_queryable(key(f"ctl/progress/{NAME}"), progress),
    ]
    others = [n for n in services if n != NAME and n not in SINKS]
    keep += [session.declare_subscriber(key(f"step/{n}"), to_queue("step")) for n in others]
    step_pub = session.declare_publisher(key(f"step/{NAME}"), congestion_control=BLOCK)
    done_pub = session.declare_publisher(key(f"ctl/done/{NAME}"), congestion_control=BLOCK)
    keep.append(session.liveliness().declare_token(key(f"live/{NAME}")))

    live: set[str] = set()
    started = ready = False
    dones: dict[tuple[str, int], dict[str, Any]] = {}
    pending: dict[tuple[str, str], dict[int, Envelope]] = defaultdict(dict)
    taken: dict[tuple[str, str], int] = defaultdict(int)

    def handle(kind: str, sample: Any) -> None:
        nonlocal started, ready
        if kind == "live":
            who = str(sample.key_expr).rsplit("/", 1)[-1]
            if sample.kind == zenoh.SampleKind.PUT:
                live.add(who)
                if not ready and (set(services) | {"coordinator"}) <= live:
                    keep.append(session.liveliness().declare_token(key(f"ready/{NAME}")))
                    ready = True
            elif who == "coordinator":
                raise Stop
        elif kind == "step":
            payload, att = sample.payload.to_bytes(), sample.attachment.to_bytes()
            (n,) = struct.unpack_from("<I", att)
            done = json.loads(att[4:4 + n])
            pos = 0
            for topic, stamp_ns, seq, length in json.loads(att[4 + n:]):
                if topic in core.inputs:
                    pending[(done["name"], topic)][seq] = Envelope(
                        topic, stamp_ns, payload[pos:pos + length], done["name"], seq)
                pos += length
            dones[(done["name"], done["tick"])] = done
        elif kind == "start":
            started = True
        elif kind == "stop":
            raise Stop

    def wait_done(name: str, tick: int) -> dict[str, Any]:
        while (name, tick) not in dones:
            handle(*events.get())
        return dones[(name, tick)]

    sent = {topic: 0 for topic in core.outputs}
    barrier: dict[tuple[str, str], int] = {}
    consumes: dict[str, bool] = {}  # learned from each service's tick-0 counts
    try:
        while not started:
            handle(*events.get())
        k = 0
        while True:
            # 4.1 the clock master's step of tick k
            if wait_done(clock, k).get("end"):
                break
            # 4.2 the tick k-1 steps of the phase-1 services whose outputs we consume
            waited = [dones[(clock, k)]]
            for name in others:
                if name != clock and k > 0 and consumes.get(name, True):
                    done = wait_done(name, k - 1)
                    if k == 1:
                        consumes[name] = any(t in core.inputs for t in done["counts"])
                    waited.append(done)
            # 4.3 the barrier: every message the counts name
            for done in waited:
                for topic, count in done["counts"].items():
                    barrier[(done["name"], topic)] = count
            wanted = {p: n for p, n in barrier.items() if p[1] in core.inputs}
            while any(s not in pending[p] for p, n in wanted.items() for s in range(taken[p], n)):
                handle(*events.get())
            # 4.4 take them in (stamp, topic, publisher, seq) order, and step
            inbox = []
            for p, n in wanted.items():
                inbox += [pending[p].pop(s) for s in range(taken[p], n)]
                taken[p] = max(taken[p], n)
            inbox.sort(key=lambda e: (e.stamp_ns, e.topic, e.publisher, e.seq))
            outs = core.step(k * tick_ns, inbox)
            # 4.5 the step sample, and the done message
            items, statuses = [], []
            for env in outs:
                seq = sent[env.topic]
                sent[env.topic] = seq + 1
                items.append([env.topic, env.stamp_ns, seq, len(env.payload)])
                if env.topic == "mission/status":
                    statuses.append([env.stamp_ns, seq, base64.b64encode(env.payload).decode()])
            done_msg: dict[str, Any] = {"name": NAME, "tick": k, "counts": dict(sent)}
            if statuses:
                last = json.loads(base64.b64decode(statuses[-1][2]))
                done_msg["status"] = last["state"] in ("reached", "failed")
                done_msg["statuses"] = statuses
            done_bytes = json.dumps(done_msg).encode()
            attachment = (struct.pack("<I", len(done_bytes)) + done_bytes
                          + json.dumps(items).encode())
            step_pub.put(b"".join(e.payload for e in outs), attachment=attachment)
            done_pub.put(done_bytes)  # tick 0, and every tick: mission/status is an output
            last_tick = k
            k += 1
        while True:  # 4.6 until the launcher stops the run
            handle(*events.get())
    except Stop:
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
