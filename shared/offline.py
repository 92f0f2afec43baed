"""Offline re-running of one service on a recording (DESIGN.md, "Runs and recordings"): feed a
recording's inputs of the service, tick by tick, exactly as the lockstep delivered them, to a
fresh instance, and collect what it publishes.

In lockstep a worker's output stamped s was published in the tick t = ceil(s / tick) * tick (a
service stamps no later than its tick, and sensor samples stamped in (t - tick, t] go out at t),
and reached the other workers at the next tick. The clock master's messages reach the workers in
the tick they were published. So the inbox of tick t is known from the stamps alone.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from vmnav.shared import topics
from vmnav.shared.bus import Envelope, Sequencer, Service, close_service, wants
from vmnav.shared.errors import RecordingError
from vmnav.shared.lockstep import check_outputs
from vmnav.shared.recording import iter_envelopes
from vmnav.shared.wiring import CLOCK_MASTER_PHASE, RunContext, build, spec


def _ceil_tick(stamp_ns: int, tick_ns: int) -> int:
    return -(-stamp_ns // tick_ns) * tick_ns


@dataclass
class Feed:
    ticks: list[int]  # every tick the run stepped
    inboxes: dict[int, list[Envelope]]  # tick -> what the service received then


def feed_of(path: Path, inputs: tuple[str, ...], tick_ns: int, exclude_publisher: str) -> Feed:
    """The ticks of a recorded run and the inbox a service with `inputs` had at each."""
    ticks: list[int] = []
    inboxes: dict[int, list[Envelope]] = defaultdict(list)
    for env in iter_envelopes(path):
        if env.topic == topics.CLOCK:
            ticks.append(env.stamp_ns)
        if not wants(inputs, env.topic) or env.publisher == exclude_publisher:
            continue
        published = _ceil_tick(env.stamp_ns, tick_ns)
        master = spec(env.publisher).phase == CLOCK_MASTER_PHASE if env.publisher else False
        inboxes[published if master else published + tick_ns].append(env)
    if not ticks:
        raise RecordingError(f"{path} has no clock: it is not a lockstep run's recording")
    for box in inboxes.values():
        box.sort(key=Envelope.order_key)
    return Feed(sorted(set(ticks)), inboxes)


def rerun(path: Path, service_name: str, ctx: RunContext,
          on_tick: Callable[[int, int], None] | None = None) -> Iterator[Envelope]:
    """Step a fresh `service_name` of `ctx` through the recording's ticks; yield its outputs,
    sequenced as the runners sequence them."""
    service: Service = build(service_name, ctx)
    feed = feed_of(path, tuple(service.inputs), ctx.config.run.tick_ns, service_name)
    sequencer = Sequencer(service_name)
    try:
        for k, t in enumerate(feed.ticks):
            outs = service.step(t, feed.inboxes.get(t, []))
            check_outputs(service, t, outs)
            yield from sequencer.stamp(outs)
            if on_tick is not None:
                on_tick(k, len(feed.ticks))
    finally:
        close_service(service)
