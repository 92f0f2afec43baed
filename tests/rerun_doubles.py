"""Service factories for `vmnav rerun --swap` tests: doubles built around the real services."""

from __future__ import annotations

from collections.abc import Sequence

from vmnav.shared.bus import Envelope, Service
from vmnav.shared.wiring import RunContext, build


class Silent:
    """The real service, stepped as usual, its outputs dropped: a swap that publishes nothing."""

    def __init__(self, inner: Service) -> None:
        self.inner = inner
        self.name, self.inputs, self.outputs = inner.name, inner.inputs, inner.outputs

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> Sequence[Envelope]:
        self.inner.step(t_ns, inbox)
        return []


def silent_mapper(name: str, ctx: RunContext) -> Silent:
    return Silent(build(name, ctx))


def not_a_service(name: str, ctx: RunContext) -> object:
    return object()
