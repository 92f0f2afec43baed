"""Every topic name of vmnav and the message type it carries (docs/DESIGN.md, "Topics and
messages").

Topic names are relative (`sensors/dvl`). On Zenoh they live under the run namespace
(`vmnav/<run_id>/sensors/dvl`); in MCAP they are channels named `/sensors/dvl`.
Patterns follow Zenoh key expressions: `*` matches one chunk, `**` any number of chunks.
"""

from __future__ import annotations

from functools import cache

from vmnav.shared import messages as m
from vmnav.shared.errors import UnknownTopicError

CLOCK = "clock"
SIM_TRUTH = "sim/truth"
DVL = "sensors/dvl"
IMU = "sensors/imu"
SONAR = "sensors/sonar"
THRUST = "control/thrust"
SETPOINT = "control/setpoint"
PROGRESS = "control/progress"
SLAM_POSE = "slam/pose"
SLAM_GRAPH = "slam/graph"
SLAM_GRAPH_PATCH = "slam/graph_patch"  # what changed since (shared/graph_feed.py)
SLAM_SCAN = "slam/scan"
SLAM_OCCUPANCY = "slam/occupancy"
SLAM_OCCUPANCY_PATCH = "slam/occupancy_patch"  # the cells changed since (shared/occupancy_feed.py)
VIRTUAL_MAP = "map/virtual"
GOAL = "mission/goal"
CANDIDATES = "planner/candidates"
PATH = "planner/path"
STATUS = "mission/status"
BENCH_BLOB = "bench/blob"
# Foxglove-native views the recorder and the live server derive (shared/viz.py)
VIZ_TRUTH = "viz/truth"
VIZ_ESTIMATE = "viz/estimate"
VIZ_TF = "viz/tf"
VIZ_KEYFRAMES = "viz/keyframes"
VIZ_SCENE = "viz/scene"
VIZ_ERROR = "viz/error"

TIMING_SUFFIX = "timing"

_TYPES: dict[str, type] = {
    CLOCK: m.Clock,
    SIM_TRUTH: m.Truth,
    DVL: m.DvlSample,
    IMU: m.ImuSample,
    SONAR: m.SonarImage,
    THRUST: m.Thrust,
    SETPOINT: m.Setpoint,
    PROGRESS: m.GuidanceProgress,
    SLAM_POSE: m.PoseEstimate,
    SLAM_GRAPH: m.PoseGraph,
    SLAM_GRAPH_PATCH: m.PoseGraph,
    SLAM_SCAN: m.KeyframeScan,
    SLAM_OCCUPANCY: m.OccupancyGrid,
    SLAM_OCCUPANCY_PATCH: m.OccupancyGrid,
    VIRTUAL_MAP: m.VirtualMap,
    GOAL: m.Goal,
    CANDIDATES: m.Candidates,
    PATH: m.PlannedPath,
    STATUS: m.MissionStatus,
    BENCH_BLOB: m.Blob,
    VIZ_TRUTH: m.PoseInFrameView,
    VIZ_ESTIMATE: m.PoseInFrameView,
    VIZ_TF: m.FrameTransformsView,
    VIZ_KEYFRAMES: m.PosesInFrameView,
    VIZ_SCENE: m.SceneUpdateView,
    VIZ_ERROR: m.EstimateError,
}


def timing(service: str) -> str:
    """The wall-clock timing topic of a service, e.g. `planner/timing`."""
    return f"{service}/{TIMING_SUFFIX}"


def is_timing(topic: str) -> bool:
    """Timing topics carry wall-clock measurements: excluded from determinism digests."""
    return topic.rsplit("/", 1)[-1] == TIMING_SUFFIX


def message_type(topic: str) -> type:
    """The message class that `topic` carries."""
    if is_timing(topic):
        return m.Timing
    try:
        return _TYPES[topic]
    except KeyError:
        known = ", ".join(sorted(_TYPES))
        raise UnknownTopicError(f"unknown topic {topic!r}; known topics: {known}") from None


def all_topics() -> tuple[str, ...]:
    return tuple(_TYPES)


@cache
def matches(pattern: str, topic: str) -> bool:
    """Whether `topic` matches `pattern` under Zenoh key-expression rules (`*`, `**`)."""
    return _match(tuple(pattern.split("/")), tuple(topic.split("/")))


def _match(pat: tuple[str, ...], top: tuple[str, ...]) -> bool:
    if not pat:
        return not top
    if pat[0] == "**":
        return any(_match(pat[1:], top[i:]) for i in range(len(top) + 1))
    if not top:
        return False
    return (pat[0] == "*" or pat[0] == top[0]) and _match(pat[1:], top[1:])


def key(namespace: str, topic: str) -> str:
    """Zenoh key of a topic in a run namespace."""
    return f"vmnav/{namespace}/{topic}"


def control_key(namespace: str, what: str) -> str:
    """Zenoh key of the run's control plane. `@` chunks never match `*`/`**` (Zenoh verbatim
    chunks), so the control plane stays out of every data subscription, the recorder's too."""
    return f"vmnav/{namespace}/@{what}"


def channel(topic: str) -> str:
    """MCAP channel name of a topic."""
    return "/" + topic


def topic_of_channel(channel_name: str) -> str:
    return channel_name.lstrip("/")
