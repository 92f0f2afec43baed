"""Swapped services (`--swap NAME=module:factory`, `[services]` in the config): checked once
before a run starts, and named in its recording.

Both runners build a service through `wiring.build`, which takes a swap from the run's config;
a Zenoh service process gets that config in the run's manifest, so a swap reaches every runner
the same way. This module only checks a run's swaps and describes them.
"""

from __future__ import annotations

from collections.abc import Iterable

from vmnav.shared import topics
from vmnav.shared.bus import Service, close_service, wants
from vmnav.shared.errors import ConfigError, VmnavError
from vmnav.shared.plugins import SERVICES_GROUP, STRATEGIES_GROUP, installed, load
from vmnav.shared.wiring import SERVICES, RunContext, build, spec

SWAPS_RECORD = "vmnav.swaps"


def parse_swap(text: str) -> tuple[str, str]:
    """`NAME=module:factory` or `NAME=entry-point-name` -> (NAME, reference)."""
    name, sep, ref = text.partition("=")
    if not sep or not name.strip() or not ref.strip():
        raise ConfigError(f"--swap {text!r}: use NAME=module:factory or NAME=PLUGIN "
                          "(vmnav services lists both)")
    return name.strip(), ref.strip()


def check_names(names: Iterable[str], services: tuple[str, ...], what: str) -> None:
    """Every name a known service of this run."""
    for name in names:
        if name not in SERVICES:
            raise ConfigError(f"{what} {name!r}: unknown service; known services: "
                              f"{', '.join(sorted(SERVICES))}")
        if name not in services:
            raise ConfigError(f"{what} {name!r}: this run has no service {name!r} (it has "
                              f"{', '.join(services)})")


def run_swaps(ctx: RunContext) -> dict[str, str]:
    """The swaps that apply to this run's services (a config file may name others too)."""
    check_names([n for n in ctx.config.services if n not in SERVICES], ctx.services,
                "[services]")
    return {n: ref for n, ref in ctx.config.services.items() if n in ctx.services}


def _trial(name: str, ctx: RunContext) -> Service:
    try:
        return build(name, ctx)
    except VmnavError:
        raise
    except Exception as exc:  # the user's factory failed: one line, not a traceback
        raise ConfigError(f"the factory of service {name!r} ({ctx.config.services.get(name)}) "
                          f"failed: {type(exc).__name__}: {exc}") from None


def check_swaps(ctx: RunContext) -> None:
    """Build each swapped service once, as its run would, and check that it is a Service and
    that everything it publishes is expected: read by another service of the run (the sinks, a
    recorder reading everything, do not count) or published by the service it replaces."""
    swaps = run_swaps(ctx)
    if not swaps:
        return
    built: dict[str, Service] = {}
    try:
        for name in swaps:
            built[name] = _trial(name, ctx)
        for name in ctx.services:
            if name not in built and not spec(name).sink:
                built[name] = build(name, ctx)
        for name in swaps:
            service = built[name]
            stray = [t for t in service.outputs if not topics.is_timing(t) and not any(
                wants(other.inputs, t) for n, other in built.items() if n != name)]
            if stray:
                replaced = build(name, RunContext(ctx.run_id, ctx.config.with_overrides(
                    services={name: spec(name).factory}), ctx.services, ctx.recording))
                built[f"{name} (built in)"] = replaced
                stray = [t for t in stray if t not in replaced.outputs]
            if stray:
                raise ConfigError(
                    f"swapped service {name!r} ({swaps[name]}) publishes "
                    f"{', '.join(stray)}, which no other service of the run expects, nor does "
                    f"the service it replaces publish it")
    finally:
        for service in built.values():
            close_service(service)


def swap_record(ctx: RunContext) -> dict[str, str]:
    """What the recording says of the swaps: each swapped factory and its package version,
    and the planner strategy when an installed plugin provides it."""
    record = {}
    for name, ref in run_swaps(ctx).items():
        loaded = load(ref, SERVICES_GROUP, f"the factory of service {name!r}")
        record[name] = loaded.describe()
        record[f"{name}.package"] = loaded.package
    strategy = ctx.config.planner.strategy
    if "planner" in ctx.services and strategy in installed(STRATEGIES_GROUP):
        loaded = load(strategy, STRATEGIES_GROUP, f"planner strategy {strategy!r}")
        record["planner.strategy"] = loaded.describe()
        record["planner.strategy.package"] = loaded.package
    return record
