"""Factories named by reference: `module:attribute`, or the name of an entry point that an
installed package declares in one of vmnav's groups.

- `vmnav.services`: a service factory, called as `factory(name=..., ctx=RunContext)` and returning
  a `Service` (shared/bus.py); `--swap planner=NAME` or `[services] planner = "NAME"` use it.
- `vmnav.strategies`: a planner strategy factory, called with the run's `VmnavConfig` and
  returning a `Strategy` (services/planner/strategies.py); `--planner NAME` uses it.

A package declares them in its pyproject.toml:

    [project.entry-points."vmnav.services"]
    my-planner = "mypkg.planner:make"
"""

from __future__ import annotations

import importlib
import os
import sys
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points, packages_distributions, version
from typing import Any

from vmnav.shared.errors import ConfigError

SERVICES_GROUP = "vmnav.services"
STRATEGIES_GROUP = "vmnav.strategies"


@dataclass(frozen=True)
class Loaded:
    """A factory and where it came from: `ref` as given, `target` its `module:attribute`, and
    the distribution that provides it with its version ("unknown" when no installed
    distribution holds the module: a file on the path, a test's module)."""

    factory: Any
    ref: str
    target: str
    entry_point: EntryPoint | None = None

    @property
    def package(self) -> str:
        """"distribution version" of the factory's module, or "unknown" (asked only for the
        record of a swap: reading every installed distribution takes a moment)."""
        if self.entry_point is not None:
            return package_of(self.entry_point)
        return _package_of_module(self.target.split(":")[0])

    def describe(self) -> str:
        return self.target if self.ref == self.target else f"{self.ref} ({self.target})"


def installed(group: str) -> dict[str, EntryPoint]:
    """The entry points of `group` that installed distributions declare, by name."""
    return {ep.name: ep for ep in entry_points(group=group)}


def _package_of_module(module: str) -> str:
    dists = packages_distributions().get(module.split(".")[0], [])
    if not dists:
        return "unknown"
    return f"{dists[0]} {version(dists[0])}"


def package_of(ep: EntryPoint) -> str:
    """"distribution version" of an entry point's package."""
    if ep.dist is not None:
        return f"{ep.dist.name} {ep.dist.version}"
    return _package_of_module(ep.module)


def load(ref: str, group: str, what: str) -> Loaded:
    """The factory `ref` names: `module:attribute`, else an entry point of `group`. `what` names
    it in errors ("the factory of service 'planner'")."""
    if ":" not in ref:
        eps = installed(group)
        if ref not in eps:
            known = ", ".join(sorted(eps)) or "none installed"
            raise ConfigError(f"{what}: {ref!r} is neither module:factory nor an installed "
                              f"{group} entry point (installed: {known})")
        ep = eps[ref]
        return Loaded(_import(ep.module, ep.attr, what), ref, ep.value, ep)
    module, _, attr = ref.partition(":")
    if not module or not attr:
        raise ConfigError(f"{what}: {ref!r} is not module:factory")
    return Loaded(_import(module, attr, what), ref, ref)


def _import(module: str, attr: str, what: str) -> Any:
    """`module.attr`, the module imported as `python -m` finds it: from the current directory
    too (last, so installed packages come first), as the Zenoh service processes, started with
    `python -m` in the launcher's directory, will."""
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        mod = importlib.import_module(module)
    except Exception as exc:  # whatever the module raises on import, said in one line
        raise ConfigError(f"{what}: module {module!r} does not import "
                          f"({type(exc).__name__}: {exc})") from None
    obj: Any = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{what}: module {module!r} has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ConfigError(f"{what}: {module}:{attr} is not callable")
    return obj
