"""The prior a mission starts from (DESIGN.md, "Runs and recordings"): the last `slam/graph`, every
keyframe's `slam/scan` and the last `slam/occupancy` of an exploration recording."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from vmnav.shared import topics
from vmnav.shared.analysis import recorded_config
from vmnav.shared.errors import RecordingError
from vmnav.shared.messages import KeyframeScan, OccupancyGrid, PoseGraph
from vmnav.shared.recording import iter_envelopes

_WANTED = (topics.SLAM_GRAPH, topics.SLAM_SCAN, topics.SLAM_OCCUPANCY)


@dataclass(frozen=True)
class Prior:
    path: Path
    graph: PoseGraph
    scans: dict[int, KeyframeScan]  # by keyframe key; keyframes that saw nothing are absent
    occupancy: OccupancyGrid
    world: str | None  # the world the exploration ran in, when the recording says


def load_prior(path: Path) -> Prior:
    """Read a prior; a file that is missing, cut short or not an exploration is a clear error.

    Read once per process and file version: an in-process mission's launcher, SLAM and mapper
    all load the same prior. Its users only read it."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return _load(path, 0, 0)  # _load reports the missing file
    return _load(path, st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=2)
def _load(path: Path, mtime_ns: int, size: int) -> Prior:
    last: dict[str, bytes] = {}
    scans: dict[int, bytes] = {}
    for env in iter_envelopes(path):
        if env.topic == topics.SLAM_SCAN:
            scans[len(scans)] = env.payload  # keyed properly once decoded, below
        elif env.topic in _WANTED:
            last[env.topic] = env.payload
    missing = [t for t in (topics.SLAM_GRAPH, topics.SLAM_OCCUPANCY) if t not in last]
    if missing:
        raise RecordingError(
            f"{path} cannot be a mission's prior: it has no {' or '.join(missing)} (record an "
            "exploration with `vmnav explore ENV` and pass that file)")
    graph = PoseGraph.decode(last[topics.SLAM_GRAPH])
    # an empty cloud cannot name its keyframe (the key travels with the points): it stays empty
    decoded = (KeyframeScan.decode(b) for b in scans.values())
    by_key = {s.key: s for s in decoded if len(s.points_xy)}
    if list(graph.keys) != list(range(len(graph.keys))):
        raise RecordingError(f"{path}: the prior's keyframe keys are not 0..N-1")
    cfg = recorded_config(path)
    return Prior(path, graph, {k: by_key[k] for k in graph.keys if k in by_key},
                 OccupancyGrid.decode(last[topics.SLAM_OCCUPANCY]),
                 cfg.mission.world if cfg else None)
