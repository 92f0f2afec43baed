"""Factories a swap must refuse, each with a one-line error."""

from __future__ import annotations

from collections.abc import Sequence

from vmnav.shared.bus import Envelope
from vmnav.shared.wiring import RunContext


def not_a_service(name: str, ctx: RunContext) -> dict[str, str]:
    return {"name": name}


class Chatty:
    """A service in form, but what it publishes nobody reads."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.inputs = ("slam/pose",)
        self.outputs = ("planner/chatter",)

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        return []


def chatty(name: str, ctx: RunContext) -> Chatty:
    return Chatty(name)
