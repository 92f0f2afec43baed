"""The occupancy map as SLAM publishes it: a whole grid now and then, patches in between.

At a keyframe SLAM publishes either the whole observed grid on `slam/occupancy` or, on
`slam/occupancy_patch`, the window of cells that changed since its previous message, the
unchanged cells in it -1 (empty when none changed). Every consumer follows both and holds the
same grid a whole message would give (`OccupancyGrid.patched`); recordings older than the
patches carry whole grids only and read the same way. docs/DESIGN.md, "Topics and messages".
"""

from __future__ import annotations

from vmnav.shared import feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import OccupancyGrid

TOPICS = (topics.SLAM_OCCUPANCY, topics.SLAM_OCCUPANCY_PATCH)


def follow(current: OccupancyGrid | None, env: Envelope) -> OccupancyGrid | None:
    """The grid after `env` (a message of one of `TOPICS`; `feed.follow`)."""
    return feed.follow(topics.SLAM_OCCUPANCY, current, env)

