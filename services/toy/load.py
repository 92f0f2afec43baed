"""Toy load: on every tick, publishes one `bench/blob` of `load_bytes` seeded random bytes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import Blob
from vmnav.shared.rng import rng_for
from vmnav.shared.wiring import RunContext


class ToyLoad:
    inputs = (topics.SIM_TRUTH,)
    outputs = (topics.BENCH_BLOB,)

    def __init__(self, name: str, size_bytes: int, rng: np.random.Generator) -> None:
        self.name, self.size, self.rng = name, size_bytes, rng
        self.index = 0

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        self.index += 1
        data = self.rng.bytes(self.size)
        return [Envelope.wrap(topics.BENCH_BLOB, t_ns, Blob(index=self.index, data=data))]


def make(name: str, ctx: RunContext) -> ToyLoad:
    return ToyLoad(name, ctx.config.toy.load_bytes, rng_for(ctx.seed, name, "payload"))
