"""The step contract (docs/DESIGN.md, "The step contract"): envelopes, the `Service` protocol and
the lockstep inbox that both runners share.

A service is a state machine driven by simulated time. At tick t every service receives, ordered by
(stamp, topic, publisher, sequence), everything published since its last step on the topics it
consumes, and returns its outputs. Each publisher numbers its messages per topic; a barrier tells a
subscriber how many messages each (publisher, topic) pair has sent, and the subscriber takes
exactly those. What arrives early waits for the next tick, what arrives late is waited for: the
result never depends on delivery order or scheduling.
"""

from __future__ import annotations

import struct
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Protocol, runtime_checkable

from vmnav.shared import topics

NS_PER_S = 1_000_000_000


@dataclass(frozen=True, slots=True)
class Envelope:
    """One message on the bus: topic, simulated stamp, encoded payload and its origin.

    `publisher` and `seq` are filled in by the runner when a service's output is published.
    """

    topic: str
    stamp_ns: int
    payload: bytes
    publisher: str = ""
    seq: int = -1

    @classmethod
    def wrap(cls, topic: str, stamp_ns: int, message: Any) -> Envelope:
        return cls(topic, int(stamp_ns), message.encode())

    def decode(self) -> Any:
        return topics.message_type(self.topic).decode(self.payload)

    def order_key(self) -> tuple[int, str, str, int]:
        return (self.stamp_ns, self.topic, self.publisher, self.seq)


# On the wire (Zenoh), the messages one publisher puts on one topic in one step travel as one
# sample: the payloads concatenated, and an attachment that says where each begins and what its
# (stamp, seq) are, after the publisher's name. A replay sends batches of one.
_HEAD = struct.Struct("<HI")  # publisher name length, message count
_ITEM = struct.Struct("<qII")  # stamp, seq, payload length


def encode_batch(envs: Sequence[Envelope]) -> tuple[bytes, bytes]:
    """(payload, attachment) of one Zenoh sample carrying `envs` (one publisher, one topic)."""
    publisher = envs[0].publisher.encode()
    head = [_HEAD.pack(len(publisher), len(envs)), publisher]
    head += [_ITEM.pack(e.stamp_ns, e.seq, len(e.payload)) for e in envs]
    return b"".join(e.payload for e in envs), b"".join(head)


def decode_batch(topic: str, payload: bytes, attachment: bytes) -> list[Envelope]:
    name_len, n = _HEAD.unpack_from(attachment)
    publisher = attachment[_HEAD.size : _HEAD.size + name_len].decode()
    offset, pos = _HEAD.size + name_len, 0
    out = []
    for _ in range(n):
        stamp_ns, seq, length = _ITEM.unpack_from(attachment, offset)
        offset += _ITEM.size
        out.append(Envelope(topic, stamp_ns, payload[pos : pos + length], publisher, seq))
        pos += length
    return out


@runtime_checkable
class Service(Protocol):
    """What every vmnav service core implements. No transport, no clock reads, no globals."""

    name: str
    inputs: tuple[str, ...]  # topic names or patterns it consumes
    outputs: tuple[str, ...]  # topic names it may publish

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> Sequence[Envelope]: ...


def close_service(service: Service) -> None:
    """Let a service release what it holds (files, say) at the end of a run, if it has anything."""
    close = getattr(service, "close", None)
    if close is not None:
        close()


def wants(service_inputs: Iterable[str], topic: str) -> bool:
    return _wants(tuple(service_inputs), topic)


@lru_cache(maxsize=4096)
def _wants(service_inputs: tuple[str, ...], topic: str) -> bool:  # asked for every message
    return any(topics.matches(p, topic) for p in service_inputs)


class Sequencer:
    """Numbers a publisher's outputs per topic and keeps the running counts the barrier carries."""

    def __init__(self, publisher: str) -> None:
        self.publisher = publisher
        self.counts: dict[str, int] = defaultdict(int)

    def stamp(self, envelopes: Sequence[Envelope]) -> list[Envelope]:
        out = []
        for env in envelopes:
            seq = self.counts[env.topic]
            self.counts[env.topic] = seq + 1
            out.append(Envelope(env.topic, env.stamp_ns, env.payload, self.publisher, seq))
        return out


Counts = dict[tuple[str, str], int]
"""Messages sent so far, per (publisher, topic)."""


class Inbox:
    """Holds what a subscriber has received and hands out exactly what a barrier says was sent."""

    def __init__(self, owner: str, inputs: Sequence[str]) -> None:
        self.owner = owner
        self.inputs = tuple(inputs)
        self._pending: dict[tuple[str, str], dict[int, Envelope]] = defaultdict(dict)
        self._taken: dict[tuple[str, str], int] = defaultdict(int)  # seqs below this were taken

    def accepts(self, topic: str, publisher: str) -> bool:
        return publisher != self.owner and _wants(self.inputs, topic)

    def put(self, env: Envelope) -> None:
        self._pending[(env.publisher, env.topic)][env.seq] = env

    def missing(self, expected: Counts) -> Counts:
        """Per pair, how many messages the barrier says were sent that have not arrived yet."""
        gaps = {}
        for pair, n in expected.items():
            if n <= self._taken[pair] or not self.accepts(pair[1], pair[0]):
                continue
            have = self._pending.get(pair, {})
            lacking = sum(1 for s in range(self._taken[pair], n) if s not in have)
            if lacking:
                gaps[pair] = lacking
        return gaps

    def take(self, expected: Counts) -> list[Envelope]:
        """Everything up to the barrier's counts, in (stamp, topic, publisher, seq) order.
        Call it only when `missing(expected)` is empty."""
        batch: list[Envelope] = []
        for pair, n in expected.items():
            first = self._taken[pair]
            if n <= first or not self.accepts(pair[1], pair[0]):
                continue
            have = self._pending[pair]
            batch.extend(have.pop(s) for s in range(first, n))
            self._taken[pair] = n
        batch.sort(key=Envelope.order_key)
        return batch
