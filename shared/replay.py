"""Replay a recording on Zenoh, and record whatever a namespace carries (the other end of a replay).

Replay publishes every message in stamp order under `vmnav/<namespace>/<topic>` with its original
(stamp, seq, publisher) attachment, paced by simulated time (`speed`) or as fast as the bus takes
it, then announces the end of the stream on `@ctl/eos` with the number of messages sent.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from vmnav.shared import topics
from vmnav.shared.bus import Envelope, decode_batch, encode_batch
from vmnav.shared.errors import RunError
from vmnav.shared.recording import RecordingWriter, iter_envelopes, read_metadata

Progress = Callable[[int, int], None]  # (messages sent, total)


def recorded_namespace(path: Path) -> str:
    return read_metadata(path).get("vmnav.run", {}).get("run_id", "replay")


def _in_stamp_order(path: Path) -> list[Envelope]:
    envs = list(iter_envelopes(path))
    if any(a.order_key() > b.order_key() for a, b in zip(envs, envs[1:], strict=False)):
        envs.sort(key=Envelope.order_key)
    return envs


def replay(
    path: Path,
    session: zenoh.Session,
    namespace: str,
    speed: float | None = 1.0,
    wait_subscribers_s: float = 10.0,
    progress: Progress | None = None,
) -> int:
    """Republish `path` on `session`. `speed=None` publishes as fast as possible. Returns the
    number of messages sent."""
    envs = _in_stamp_order(path)
    pubs: dict[str, zenoh.Publisher] = {}
    for env in envs:
        if env.topic not in pubs:
            pubs[env.topic] = session.declare_publisher(
                topics.key(namespace, env.topic), congestion_control=zenoh.CongestionControl.BLOCK
            )
    _wait_matching(pubs, wait_subscribers_s)
    eos = session.declare_publisher(topics.control_key(namespace, "ctl/eos"),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    wall0 = time.monotonic()
    t0 = envs[0].stamp_ns if envs else 0
    for i, env in enumerate(envs):
        if speed is not None:
            lag = (env.stamp_ns - t0) / 1e9 / speed - (time.monotonic() - wall0)
            if lag > 0:
                time.sleep(lag)
        payload, attachment = encode_batch([env])
        pubs[env.topic].put(payload, attachment=attachment)
        if progress is not None and (i % 100 == 0 or i == len(envs) - 1):
            progress(i + 1, len(envs))
    eos.put(json.dumps({"count": len(envs)}).encode())
    return len(envs)


def _wait_matching(pubs: dict[str, zenoh.Publisher], timeout_s: float) -> None:
    """Messages published before a subscriber is known are lost: wait until one is matched."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(p.matching_status.matching for p in pubs.values()):
            return
        time.sleep(0.05)


def record_namespace(
    session: zenoh.Session,
    namespace: str,
    out: Path,
    stop: threading.Event,
    chunk_size_bytes: int = 1 << 20,
    idle_timeout_s: float | None = None,
    on_message: Callable[[int], None] | None = None,
) -> int:
    """Write every data message of `namespace` to `out` as it arrives, until the end-of-stream
    announcement has been matched by as many messages, `stop` is set, or nothing arrives for
    `idle_timeout_s`. Returns the number of messages written."""
    q: queue.SimpleQueue[tuple[str, zenoh.Sample]] = queue.SimpleQueue()
    prefix = len(f"vmnav/{namespace}/")
    subs = [
        session.declare_subscriber(topics.key(namespace, "**"), lambda s: q.put(("data", s))),
        session.declare_subscriber(topics.control_key(namespace, "ctl/eos"),
                                   lambda s: q.put(("eos", s))),
    ]
    writer = RecordingWriter(out, {"vmnav.run": {"run_id": namespace, "runner": "record"}},
                             chunk_size_bytes)
    expected: int | None = None
    last = time.monotonic()
    try:
        while not stop.is_set() and (expected is None or writer.count < expected):
            try:
                kind, s = q.get(timeout=0.2)
            except queue.Empty:
                if idle_timeout_s is not None and time.monotonic() - last > idle_timeout_s:
                    break
                continue
            last = time.monotonic()
            if kind == "eos":
                expected = json.loads(s.payload.to_bytes())["count"]
                continue
            att = s.attachment.to_bytes() if s.attachment is not None else b""
            for env in decode_batch(str(s.key_expr)[prefix:], s.payload.to_bytes(), att):
                writer.write(env)
            if on_message is not None:
                on_message(writer.count)
    finally:
        writer.close()
        for sub in subs:
            sub.undeclare()
    if expected is not None and writer.count < expected:
        raise RunError(f"stream ended with {writer.count} of {expected} messages received")
    return writer.count

