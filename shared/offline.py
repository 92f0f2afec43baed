"""Offline re-running of one service on a recording (docs/DESIGN.md, "Runs and recordings"): feed a
recording's inputs of the service, tick by tick, exactly as the lockstep delivered them, to a
fresh instance, and collect what it publishes.

In lockstep a worker's output stamped s was published in the tick t = ceil(s / tick) * tick (a
service stamps no later than its tick, and sensor samples stamped in (t - tick, t] go out at t),
and reached the other workers at the next tick. The clock master's messages reach the workers in
the tick they were published. So the inbox of tick t is known from the stamps alone.

`rerun_to_recording` writes what the fresh (or swapped) instance publishes to a recording and
compares it, message by message per topic, with what the recorded instance published
(`vmnav rerun`); `decision_table` sets a re-planning's decisions beside the recorded ones
(`vmnav replan`).
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vmnav.shared import topics
from vmnav.shared.analysis import recorded_config
from vmnav.shared.bus import Envelope, Sequencer, Service, close_service, wants
from vmnav.shared.config import VmnavConfig, with_file
from vmnav.shared.errors import ConfigError, RecordingError
from vmnav.shared.lockstep import check_outputs
from vmnav.shared.msgdiff import describe
from vmnav.shared.recording import RecordingWriter, iter_envelopes
from vmnav.shared.wiring import CLOCK_MASTER_PHASE, RunContext, build, spec

Factory = Callable[..., Service]  # called as factory(name=..., ctx=RunContext)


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


def load_factory(text: str) -> Factory:
    """The service factory `text` names: `module:function`, or an installed `vmnav.services`
    entry point (shared/plugins.py, the same resolution a live run's --swap uses)."""
    from vmnav.shared.plugins import SERVICES_GROUP, load

    return load(text, SERVICES_GROUP, f"factory {text!r}").factory  # type: ignore[no-any-return]


def parse_swap(text: str) -> tuple[str, str]:
    """(service name, factory) of a `NAME=factory` swap (shared/swaps.py)."""
    from vmnav.shared.swaps import parse_swap as parse

    name, ref = parse(text)
    spec(name)  # an unknown service name fails here
    return name, ref


def check_rerunnable(service_name: str) -> None:
    """A service a recording can be re-run through: a worker that publishes something."""
    s = spec(service_name)
    if s.phase == CLOCK_MASTER_PHASE:
        raise ConfigError(f"{service_name} is the clock master: the recording's ticks and "
                          "inputs come from it, so it cannot be re-run on them; re-run a "
                          "service it feeds")
    if s.sink:
        raise ConfigError(f"{service_name} publishes nothing: there are no outputs to re-run "
                          "and compare")


def rerun_config(path: Path, overlay: Path | None = None) -> VmnavConfig:
    """The config of a re-run: the recording's, with the values the `overlay` file (TOML or
    JSON) sets replacing its own. The tick stays the recording's: the re-run steps on its ticks."""
    cfg = recorded_config(path)
    if cfg is None:
        raise RecordingError(f"{path} has no vmnav.config metadata: not a vmnav run")
    if overlay is None:
        return cfg
    changed = with_file(cfg, overlay)
    if changed.run.tick_ns != cfg.run.tick_ns:
        raise ConfigError(f"{overlay} changes the tick: a re-run steps on the recording's "
                          f"ticks ({cfg.run.tick_ns} ns)")
    return changed


def _fresh(service_name: str, ctx: RunContext, factory: Factory | None) -> Service:
    if factory is None:
        return build(service_name, ctx)
    service = factory(name=service_name, ctx=ctx)
    if not isinstance(service, Service):
        raise ConfigError(f"the swapped factory of {service_name!r} did not return a Service")
    return service


class Rerun:
    """A fresh `service_name` of `ctx` (built by `factory`, else by the wiring table's), ready to
    step through the recording's ticks. Built, and its feed read, at once: a service that does not
    build or a recording that is no lockstep run fails here, before anything is written."""

    def __init__(self, path: Path, service_name: str, ctx: RunContext,
                 factory: Factory | None = None) -> None:
        check_rerunnable(service_name)
        self.path, self.name = Path(path), service_name
        self.service: Service = _fresh(service_name, ctx, factory)
        try:
            self.feed = feed_of(path, tuple(self.service.inputs), ctx.config.run.tick_ns,
                                service_name)
        except BaseException:
            close_service(self.service)
            raise

    def outputs(self, on_tick: Callable[[int, int], None] | None = None) -> Iterator[Envelope]:
        """Step the service through every tick; yield its outputs, sequenced as the runners
        sequence them. `on_tick(k, ticks)` after each tick."""
        service, feed = self.service, self.feed
        sequencer = Sequencer(self.name)
        try:
            for k, t in enumerate(feed.ticks):
                outs = service.step(t, feed.inboxes.get(t, []))
                check_outputs(service, t, outs)
                yield from sequencer.stamp(outs)
                if on_tick is not None:
                    on_tick(k, len(feed.ticks))
        finally:
            close_service(service)


def rerun(path: Path, service_name: str, ctx: RunContext,
          on_tick: Callable[[int, int], None] | None = None,
          factory: Factory | None = None) -> Iterator[Envelope]:
    """The outputs of `service_name` re-run on the recording at `path` (see `Rerun`)."""
    return Rerun(path, service_name, ctx, factory).outputs(on_tick)


# ---------------------------------------------------------------------------------------------
# Comparing a re-run's outputs with the recorded ones


@dataclass(frozen=True)
class Difference:
    index: int  # the message's place among its topic's messages (the publisher's sequence)
    stamp_ns: int
    what: str


@dataclass
class TopicComparison:
    """One output topic: the k-th re-run message against the k-th recorded one."""

    topic: str
    compared: bool  # False for wall-clock timing topics: counted, never compared
    recorded: int = 0
    rerun: int = 0
    identical: int = 0
    first: Difference | None = None

    @property
    def differ(self) -> int:
        return max(self.recorded, self.rerun) - self.identical if self.compared else 0

    def to_json(self) -> dict[str, Any]:
        first = None if self.first is None else {
            "index": self.first.index, "stamp_ns": self.first.stamp_ns,
            "t_s": self.first.stamp_ns / 1e9, "what": self.first.what}
        return {"topic": self.topic, "compared": self.compared, "recorded": self.recorded,
                "rerun": self.rerun, "identical": self.identical if self.compared else None,
                "differ": self.differ if self.compared else None, "first_difference": first}


def _pair(topic: str, index: int, old: Envelope | None, new: Envelope | None) -> Difference | None:
    """How the index-th recorded and re-run messages of a topic differ, or None."""
    if old is None or new is None:
        env = old or new
        assert env is not None
        what = "missing from the re-run" if new is None else "not in the recording"
        return Difference(index, env.stamp_ns, what)
    if old.stamp_ns == new.stamp_ns and old.payload == new.payload:
        return None
    parts = []
    if old.stamp_ns != new.stamp_ns:
        parts.append(f"stamped {new.stamp_ns / 1e9:.3f} s, recorded {old.stamp_ns / 1e9:.3f} s")
    if old.payload != new.payload:
        parts.append(describe(topic, old.payload, new.payload))
    return Difference(index, old.stamp_ns, "; ".join(parts))


class Comparison:
    """Compares a re-run's outputs, as they come, with the recorded ones of the same publisher.

    Recorded messages are read from `recorded` only as far as a re-run message needs its
    counterpart, so neither side is held whole in memory while they keep pace."""

    def __init__(self, recorded: Iterable[Envelope]) -> None:
        self._recorded = iter(recorded)
        self._old: dict[str, deque[Envelope]] = defaultdict(deque)
        self._new: dict[str, deque[Envelope]] = defaultdict(deque)
        self._paired: dict[str, int] = defaultdict(int)
        self.topics: dict[str, TopicComparison] = {}

    def _tally(self, topic: str) -> TopicComparison:
        if topic not in self.topics:
            self.topics[topic] = TopicComparison(topic, not topics.is_timing(topic))
        return self.topics[topic]

    def _match(self, topic: str) -> None:
        old, new = self._old[topic], self._new[topic]
        while old and new:
            self._count(topic, old.popleft(), new.popleft())

    def _count(self, topic: str, a: Envelope | None, b: Envelope | None) -> None:
        tally = self._tally(topic)
        index = self._paired[topic]
        self._paired[topic] += 1
        if not tally.compared:
            return
        diff = _pair(topic, index, a, b)
        if diff is None:
            tally.identical += 1
        elif tally.first is None:
            tally.first = diff

    def _pull(self) -> bool:
        env = next(self._recorded, None)
        if env is None:
            return False
        self._tally(env.topic).recorded += 1
        self._old[env.topic].append(env)
        self._match(env.topic)
        return True

    def add(self, env: Envelope) -> None:
        """One message the re-run published."""
        self._tally(env.topic).rerun += 1
        self._new[env.topic].append(env)
        self._match(env.topic)
        while self._new[env.topic] and self._pull():
            pass

    def finish(self) -> list[TopicComparison]:
        """Every topic's tally, once the re-run is over; what is left unpaired differs."""
        while self._pull():
            pass
        for topic in self.topics:
            for env in self._old.pop(topic, ()):
                self._count(topic, env, None)
            for env in self._new.pop(topic, ()):
                self._count(topic, None, env)
        return sorted(self.topics.values(), key=lambda t: t.topic)


@dataclass
class RerunReport:
    service: str
    topics: list[TopicComparison]
    kept: list[Envelope] = field(default_factory=list)  # the re-run's messages on `keep` topics

    @property
    def identical(self) -> bool:
        """Every compared message equal to the recorded one, none missing, none extra."""
        return all(t.differ == 0 for t in self.topics)

    def first_difference(self) -> tuple[str, Difference] | None:
        """The earliest first difference over all topics (by stamp, then topic)."""
        firsts = [(t.first.stamp_ns, t.topic, t.first) for t in self.topics if t.first]
        if not firsts:
            return None
        _, topic, diff = min(firsts, key=lambda f: (f[0], f[1]))
        return topic, diff

    def to_json(self) -> dict[str, Any]:
        return {"service": self.service, "identical": self.identical,
                "topics": [t.to_json() for t in self.topics]}


def rerun_to_recording(run: Rerun, out: Path, metadata: dict[str, dict[str, str]],
                       keep: tuple[str, ...] = (),
                       on_tick: Callable[[int, int], None] | None = None) -> RerunReport:
    """Step `run` through its recording, write everything the service publishes to `out` (with
    `metadata`), and compare it per topic with what the recorded instance published."""
    comparison = Comparison(e for e in iter_envelopes(run.path) if e.publisher == run.name)
    kept: list[Envelope] = []
    writer = RecordingWriter(out, metadata)
    try:
        for env in run.outputs(on_tick):
            writer.write(env)
            comparison.add(env)
            if env.topic in keep:
                kept.append(env)
    finally:
        writer.close()
    return RerunReport(run.name, comparison.finish(), kept)


# ---------------------------------------------------------------------------------------------
# Re-planning: the decisions


@dataclass(frozen=True)
class Decision:
    """One replan's choice in the recording and in the re-run ("-": that one did not replan)."""

    replan: int
    t_s: float
    recorded: str
    new: str
    same: bool

    def to_json(self) -> dict[str, Any]:
        return {"replan": self.replan, "t_s": self.t_s, "recorded": self.recorded,
                "new": self.new, "same": self.same}


def _decisions(envs: Iterable[Envelope]) -> dict[int, tuple[int, Any]]:
    return {m.replan: (e.stamp_ns, m) for e in envs if e.topic == topics.PATH
            for m in [e.decode()]}


def _show_decision(d: tuple[int, Any] | None) -> str:
    if d is None:
        return "-"
    m = d[1]
    if m.kind == "none":
        return f"failed: {m.reason}"
    return f"{m.kind} ({m.waypoint[0]:.1f}, {m.waypoint[1]:.1f})"


def decision_table(recorded: Iterable[Envelope], new: Iterable[Envelope]) -> list[Decision]:
    """Every replan of either run (their planner/path messages), the two choices side by side;
    `same`: the same stamp and the same path message."""
    old_d, new_d = _decisions(recorded), _decisions(new)
    rows = []
    for n in sorted(set(old_d) | set(new_d)):
        o, w = old_d.get(n), new_d.get(n)
        same = o is not None and w is not None and o[0] == w[0] and o[1] == w[1]
        stamp = (o or w)[0]  # type: ignore[index]
        rows.append(Decision(n, stamp / 1e9, _show_decision(o), _show_decision(w), same))
    return rows
