"""A message SLAM publishes whole now and then and as patches in between (the occupancy grid,
`shared/occupancy_feed.py`; the pose graph, `shared/graph_feed.py`): the one rule by which
every consumer follows such a pair of topics."""

from __future__ import annotations

from typing import Any, TypeVar

from vmnav.shared.bus import Envelope

M = TypeVar("M")


def follow(whole_topic: str, current: M | None, env: Envelope) -> M | None:
    """The message after `env`: a message on `whole_topic` replaces what was held, a patch is
    applied to it (`current.patched(patch)`). A patch with nothing before it (a recording that
    starts late) leaves nothing to patch: it stays unknown until the next whole message."""
    message: Any = env.decode()
    if env.topic == whole_topic:
        return message
    return None if current is None else current.patched(message)  # type: ignore[attr-defined]
