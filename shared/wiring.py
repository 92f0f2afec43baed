"""Which services exist, what builds them, and which run together: declared here, in one place.

A service is named by its factory's import path, so nothing here imports a service: the runners
build only the services a run needs, and services never import each other.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from vmnav.shared.bus import Service
from vmnav.shared.config import VmnavConfig, config_from_json
from vmnav.shared.errors import ConfigError
from vmnav.shared.plugins import SERVICES_GROUP, load

CLOCK_MASTER_PHASE = 0
WORKER_PHASE = 1


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    factory: str  # "module:function", called with a RunContext
    phase: int = WORKER_PHASE  # 0: the clock master steps first in each tick; 1: everyone else
    flush: bool = False  # steps once more after the last tick to take what is still in flight
    sink: bool = False  # publishes nothing: a tick need not wait for it (the flush does)


SERVICES: dict[str, ServiceSpec] = {
    spec.name: spec
    for spec in (
        ServiceSpec("toy-plant", "vmnav.services.toy.plant:make", CLOCK_MASTER_PHASE),
        ServiceSpec("toy-controller", "vmnav.services.toy.controller:make"),
        ServiceSpec("toy-load-1", "vmnav.services.toy.load:make"),
        ServiceSpec("toy-load-2", "vmnav.services.toy.load:make"),
        ServiceSpec("toy-load-3", "vmnav.services.toy.load:make"),
        ServiceSpec("recorder", "vmnav.services.recorder.service:make", flush=True, sink=True),
        ServiceSpec("sim", "vmnav.services.sim.service:make", CLOCK_MASTER_PHASE),
        ServiceSpec("control", "vmnav.services.control.service:make"),
        ServiceSpec("slam", "vmnav.services.slam.service:make"),
        ServiceSpec("mapper", "vmnav.services.mapper.service:make"),
        ServiceSpec("planner", "vmnav.services.planner.service:make"),
        ServiceSpec("mission", "vmnav.services.mission.service:make"),
    )
}

GRAPHS: dict[str, tuple[str, ...]] = {
    # the foundation's demo: a toy plant driven to a target by a toy controller, recorded
    "toy": ("toy-plant", "toy-controller", "recorder"),
    # the AUV driven along a route on a chosen pose source (`vmnav drive`)
    "drive": ("sim", "mission", "control", "recorder"),
    # the prior exploration: the route driven on SLAM's pose (`vmnav explore`)
    "explore": ("sim", "slam", "mission", "control", "recorder"),
    # a mission: SLAM and the virtual map from a prior, the planner steering (`vmnav mission`)
    "mission": ("sim", "slam", "mapper", "mission", "planner", "control", "recorder"),
    # six services for `vmnav bench bus`
    "bench": ("toy-plant", "toy-controller", "toy-load-1", "toy-load-2", "toy-load-3", "recorder"),
}


@dataclass(frozen=True)
class RunContext:
    """What every service of a run is told at start: the run's manifest."""

    run_id: str
    config: VmnavConfig
    services: tuple[str, ...]
    recording: Path | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def seed(self) -> int:
        return self.config.run.seed

    def to_json(self) -> str:
        return json.dumps(
            {
                "run_id": self.run_id,
                "config": json.loads(self.config.to_json()),
                "services": list(self.services),
                "recording": str(self.recording) if self.recording else None,
                "metadata": self.metadata,
            }
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> RunContext:
        d = json.loads(text)
        return cls(
            d["run_id"],
            config_from_json(json.dumps(d["config"])),
            tuple(d["services"]),
            Path(d["recording"]) if d["recording"] else None,
            d["metadata"],
        )


def spec(name: str) -> ServiceSpec:
    try:
        return SERVICES[name]
    except KeyError:
        raise ConfigError(
            f"unknown service {name!r}; known services: {', '.join(sorted(SERVICES))}"
        ) from None


def graph(name: str) -> tuple[str, ...]:
    try:
        return GRAPHS[name]
    except KeyError:
        raise ConfigError(f"unknown run graph {name!r}; known: {', '.join(GRAPHS)}") from None


def factory_ref(name: str, config: VmnavConfig) -> str:
    """What builds service `name` in a run: its swap in `config.services`, else the table's."""
    return config.services.get(name) or spec(name).factory


def build(name: str, ctx: RunContext) -> Service:
    """Import and call the factory of service `name` (swapped or not: `factory_ref`)."""
    ref = factory_ref(name, ctx.config)
    what = f"the factory of service {name!r}"
    factory = load(ref, SERVICES_GROUP, what).factory
    service = factory(name=name, ctx=ctx)
    if not isinstance(service, Service):
        raise ConfigError(f"{what} ({ref}) returned {type(service).__name__}, not a Service "
                          "(name, inputs, outputs and step(t_ns, inbox); shared/bus.py)")
    return service


@dataclass(frozen=True)
class Schedule:
    """The order of one tick: phases of services that step together, then who flushes at the end."""

    phases: tuple[tuple[str, ...], ...]
    flush: tuple[str, ...]

    @classmethod
    def of(cls, services: tuple[str, ...]) -> Schedule:
        phases = tuple(
            tuple(n for n in services if spec(n).phase == p)
            for p in (CLOCK_MASTER_PHASE, WORKER_PHASE)
        )
        if len(phases[0]) != 1:
            raise ConfigError(
                f"a run needs exactly one clock master, got {list(phases[0]) or 'none'}"
            )
        return cls(tuple(p for p in phases if p), tuple(n for n in services if spec(n).flush))
