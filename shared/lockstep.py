"""The lockstep rules that both runners share, and the in-process runner.

One tick at t: the clock master steps, then every other service steps on what the clock master just
published plus what everybody else published in the previous tick. The run ends after the tick
whose last mission status is terminal, or the tick that reaches the time limit (`ends_after`);
then the flushing services (the recorder) step once more, to take what is still in flight.

The in-process runner drives the ticks from one loop (`drive`); the Zenoh runner has no such loop:
each service applies the same rules to the steps it receives (shared/zenoh_service.py).
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Protocol

from vmnav.shared import topics
from vmnav.shared.bus import Counts, Envelope, Inbox, Sequencer, Service, close_service
from vmnav.shared.errors import RunError
from vmnav.shared.messages import MissionStatus
from vmnav.shared.wiring import RunContext, Schedule, build

WATCHED = (topics.STATUS,)  # what the loop itself reads to decide when a run ends


@dataclass
class RunResult:
    end_ns: int
    ticks: int
    status: MissionStatus | None
    stop_reason: str  # "terminal", "time-limit", "interrupted"


class Backend(Protocol):
    def step_tick(self, phases: Phases, t_ns: int) -> list[Envelope]:
        """Step every phase of one tick at t, in order; return the watched envelopes published."""
        ...

    def close(self) -> None: ...


Phases = Sequence[Sequence[str]]
TickCallback = Callable[[int, MissionStatus | None], None]


def ends_after(terminal: bool | None, t_ns: int, max_sim_time_ns: int) -> str | None:
    """Why the run ends after the tick at `t_ns`, or None when it goes on. `terminal` is whether
    the last mission status published in that tick is terminal (None: no status that tick)."""
    if terminal:
        return "terminal"
    if t_ns >= max_sim_time_ns:
        return "time-limit"
    return None


def drive(
    backend: Backend,
    schedule: Schedule,
    tick_ns: int,
    max_sim_time_ns: int,
    on_tick: TickCallback | None = None,
) -> RunResult:
    """Advance simulated time tick by tick until the mission ends or time runs out."""
    status: MissionStatus | None = None
    k, t = 0, 0
    reason = "time-limit"
    try:
        while True:
            t = k * tick_ns
            terminal = None
            for env in backend.step_tick(schedule.phases, t):
                if env.topic == topics.STATUS:
                    status = env.decode()
                    terminal = status.terminal
            k += 1
            if on_tick is not None:
                on_tick(t, status)
            why = ends_after(terminal, t, max_sim_time_ns)
            if why is not None:
                reason = why
                break
    except KeyboardInterrupt:
        reason = "interrupted"
    if schedule.flush and reason != "interrupted":  # an interrupted tick may still be running
        backend.step_tick((schedule.flush,), t)
    return RunResult(t, k, status, reason)


def check_outputs(service: Service, t_ns: int, envs: Sequence[Envelope]) -> None:
    """A service may publish only on its declared outputs, stamped no later than the tick."""
    for env in envs:
        if env.topic not in service.outputs:
            raise RunError(
                f"service {service.name} published on {env.topic!r}, which is not among its "
                f"declared outputs {list(service.outputs)}"
            )
        if env.stamp_ns > t_ns:
            raise RunError(
                f"service {service.name} stamped a {env.topic} message {env.stamp_ns} ns, after "
                f"the tick {t_ns} ns"
            )


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep what exists now (modules, the services just built, the prior) out of the garbage
    collector's passes for the duration: a full collection would walk it all, again and again,
    for nothing that a run frees. Unfrozen afterwards, so that a long-lived caller loses nothing."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


class InprocBackend:
    """All services in one process on an in-memory bus, with the same barrier as over Zenoh."""

    def __init__(self, services: Sequence[Service]) -> None:
        self.services = {s.name: s for s in services}
        self.inboxes = {s.name: Inbox(s.name, s.inputs) for s in services}
        self.sequencers = {s.name: Sequencer(s.name) for s in services}
        self.counts: Counts = {}

    def step_tick(self, phases: Phases, t_ns: int) -> list[Envelope]:
        watched = []
        for names in phases:
            watched += self._step_phase(names, t_ns)
        return watched

    def _step_phase(self, names: Sequence[str], t_ns: int) -> list[Envelope]:
        expected = dict(self.counts)  # the barrier: what was sent before this phase
        published: list[Envelope] = []
        for name in names:
            service = self.services[name]
            outs = service.step(t_ns, self.inboxes[name].take(expected))
            check_outputs(service, t_ns, outs)
            published.extend(self.sequencers[name].stamp(outs))
        for env in published:
            for inbox in self.inboxes.values():
                if inbox.accepts(env.topic, env.publisher):
                    inbox.put(env)
            pair = (env.publisher, env.topic)
            self.counts[pair] = max(self.counts.get(pair, 0), env.seq + 1)
        return [e for e in published if e.topic in WATCHED]

    def close(self) -> None:
        for service in self.services.values():
            close_service(service)


def run_inproc(ctx: RunContext, on_tick: TickCallback | None = None) -> RunResult:
    """Run every service of `ctx` in this process."""
    schedule = Schedule.of(ctx.services)
    backend = InprocBackend([build(name, ctx) for name in ctx.services])
    try:
        with frozen_heap():
            return drive(backend, schedule, ctx.config.run.tick_ns,
                         round(ctx.config.run.max_sim_time_s * 1e9), on_tick)
    finally:
        backend.close()
