"""The prior a mission starts from (docs/DESIGN.md, "Runs and recordings"): the graph (the last
whole `slam/graph` with the patches after it), every keyframe's `slam/scan` and the occupancy
grid (the last whole `slam/occupancy` with the patches after it) of an exploration recording
(`read_exploration`).

Finding those means reading the whole recording (a 24-minute exploration is some 250 MB of
sonar images: tens of seconds), and every process of a mission that needs the prior (the
launcher, SLAM, the mapper) would read it. So the first read writes a compact copy beside the
recording, `<name>.prior.npz`: the encoded payloads of just those messages (a few MB, read in
milliseconds, decoded by the same message types). It holds the recording's size and mtime and
a format version; when any differs (the exploration was recorded again), it is ignored and
written afresh. A directory that cannot be written just means reading the recording each time.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from vmnav.shared import graph_feed, occupancy_feed, topics
from vmnav.shared.analysis import recorded_config
from vmnav.shared.bus import Envelope
from vmnav.shared.errors import RecordingError
from vmnav.shared.messages import KeyframeScan, OccupancyGrid, PoseGraph
from vmnav.shared.recording import iter_envelopes

COMPACT_VERSION = 1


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


def compact_path(path: Path) -> Path:
    """Where the compact copy of recording `path`'s prior lives."""
    return Path(path).with_suffix(".prior.npz")


@lru_cache(maxsize=2)
def _load(path: Path, mtime_ns: int, size: int) -> Prior:
    stamp = np.array([COMPACT_VERSION, size, mtime_ns], np.int64)
    payloads = _read_compact(compact_path(path), stamp)
    if payloads is None:
        payloads = _read_recording(path)
        _write_compact(compact_path(path), stamp, payloads)
    return _decode(path, *payloads)


@dataclass(frozen=True)
class ExplorationMap:
    """What a mission reads of an exploration recording, as recorded."""

    graph: Envelope | None  # the last graph, whole (on slam/graph, stamped as the last message)
    scans: list[Envelope]  # every slam/scan, in recorded order
    occupancy: OccupancyGrid | None  # the last whole slam/occupancy with the patches after it

    def missing(self) -> list[str]:
        """The topics it lacks to be a prior."""
        return [t for t, v in ((topics.SLAM_GRAPH, self.graph),
                               (topics.SLAM_OCCUPANCY, self.occupancy)) if v is None]


def read_exploration(path: Path, scans: bool = True) -> ExplorationMap:
    """One pass over recording `path` for its `ExplorationMap` (scans=False: without them)."""
    graph, last, kept, occupancy = None, None, [], None
    for env in iter_envelopes(path):
        if env.topic == topics.SLAM_SCAN:
            if scans:
                kept.append(env)
        elif env.topic in graph_feed.TOPICS:
            graph, last = graph_feed.follow(graph, env), env
        elif env.topic in occupancy_feed.TOPICS:
            occupancy = occupancy_feed.follow(occupancy, env)
    if last is not None and last.topic != topics.SLAM_GRAPH and graph is not None:
        # the last graph whole, as the patches after the last whole one made it
        last = Envelope(topics.SLAM_GRAPH, last.stamp_ns, graph.encode(), last.publisher,
                        last.seq)
    return ExplorationMap(last if graph is not None else None, kept, occupancy)


Payloads = tuple[bytes, list[bytes], bytes, str]
"""The encoded last graph, every scan in recorded order, the last occupancy, and the world."""


def _read_recording(path: Path) -> Payloads:
    found = read_exploration(path)
    if missing := found.missing():
        raise RecordingError(
            f"{path} cannot be a mission's prior: it has no {' or '.join(missing)} (record an "
            "exploration with `vmnav explore ENV` and pass that file)")
    assert found.graph is not None and found.occupancy is not None
    cfg = recorded_config(path)
    world = cfg.mission.world if cfg else ""
    return (found.graph.payload, [s.payload for s in found.scans], found.occupancy.encode(),
            world)


def _read_compact(path: Path, stamp: np.ndarray) -> Payloads | None:
    """The payloads of a compact prior written for this very recording, else None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not np.array_equal(z["stamp"], stamp):
                return None
            blob, ends = z["scans"].tobytes(), z["scan_ends"].tolist()
            scans = [blob[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]
            return z["graph"].tobytes(), scans, z["occupancy"].tobytes(), str(z["world"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # absent, cut short,
        return None  # or of another layout


def _write_compact(path: Path, stamp: np.ndarray, payloads: Payloads) -> None:
    graph, scans, occupancy, world = payloads
    arrays = {"stamp": stamp, "graph": np.frombuffer(graph, np.uint8),
              "scans": np.frombuffer(b"".join(scans), np.uint8),
              "scan_ends": np.cumsum([len(s) for s in scans], dtype=np.int64),
              "occupancy": np.frombuffer(occupancy, np.uint8), "world": np.array(world)}
    save_beside(path, arrays)  # a read-only directory: the next process reads the recording again


def save_beside(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an .npz copy of something derived from a recording next to it, or nothing when the
    directory cannot be written. Written whole, then renamed: processes that read it at once see
    all or nothing."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide it from other users
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        pass


def _decode(path: Path, graph_b: bytes, scans_b: list[bytes], occupancy_b: bytes,
            world: str) -> Prior:
    graph = PoseGraph.decode(graph_b)
    # an empty cloud cannot name its keyframe (the key travels with the points): it stays empty
    decoded = (KeyframeScan.decode(b) for b in scans_b)
    by_key = {s.key: s for s in decoded if len(s.points_xy)}
    if list(graph.keys) != list(range(len(graph.keys))):
        raise RecordingError(f"{path}: the prior's keyframe keys are not 0..N-1")
    return Prior(path, graph, {k: by_key[k] for k in graph.keys if k in by_key},
                 OccupancyGrid.decode(occupancy_b), world or None)
