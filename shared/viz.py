"""Foxglove-native views of a run, derived from its messages: the `viz/*` topics.

vmnav's own messages stay what the services exchange (a pose with its covariance, a graph with its
factors, candidates with their utility terms); Foxglove's 3D panel draws only its own schemas. So
the recorder, and the live server, derive from what they receive:

| topic | schema | from |
| --- | --- | --- |
| `viz/truth` | foxglove.PoseInFrame | `sim/truth`, one per tick |
| `viz/estimate` | foxglove.PoseInFrame | `slam/pose` |
| `viz/tf` | foxglove.FrameTransforms | `slam/pose`: map -> base_link, base_link -> sonar |
| `viz/keyframes` | foxglove.PosesInFrame | `slam/graph` and its patches |
| `viz/error` | vmnav.EstimateError (JSON) | `slam/pose` against the last `sim/truth` |
| `viz/scene` | foxglove.SceneUpdate | the world's structures (once), `mission/goal`, |
| | | `planner/path`, `planner/candidates` (with utilities), `slam/graph` and its patches |
| | | (95 % ellipses) |

Each SceneUpdate carries only the entities that changed (ids `structures`, `goal`, `path`,
`candidates`, `ellipses`), so a viewer keeps the rest. The derivation is a pure function of the
messages in order: a recording's `viz/*` topics are as deterministic as the rest.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from vmnav.shared import graph_feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import (
    SONAR_FRAME,
    EstimateError,
    MessageError,
    _pose_xy_yaw,
    _set_stamp,
)

MAP, BASE = "map", "base_link"
CHI2_2DOF_95 = 5.991  # chi-square 0.95 quantile, 2 degrees of freedom: the 95 % ellipse
ELLIPSE_POINTS = 24
PUBLISHER = "viz"

_STRUCTURE = Color(r=0.55, g=0.55, b=0.6, a=1.0)
_PATH = Color(r=0.1, g=0.8, b=0.2, a=1.0)
_CANDIDATE = Color(r=0.9, g=0.6, b=0.1, a=0.7)
_CHOSEN = Color(r=1.0, g=0.3, b=0.1, a=1.0)
_GOAL = Color(r=0.9, g=0.1, b=0.9, a=1.0)
_ELLIPSE = Color(r=0.2, g=0.5, b=1.0, a=0.8)


# Long runs of points and poses are written as protobuf wire bytes with numpy and parsed in
# one call: building one Python message object per point was most of the views' cost. The
# parsed message equals the one built field by field, so it serialises to the same bytes.
_POINT3 = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"),
                    ("y", "<f8")])  # one LinePrimitive.points entry (field 5): Point3 x, y
_POSE = np.dtype([("tag", "u1"), ("len", "u1"),
                  ("tp", "u1"), ("lp", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"),
                  ("y", "<f8"),
                  ("to", "u1"), ("lo", "u1"), ("tz", "u1"), ("qz", "<f8"), ("tw", "u1"),
                  ("qw", "<f8")])  # one PosesInFrame.poses entry (field 3): position x, y;
#                                   orientation z, w


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _points_field(xy: Iterable[Sequence[float]]) -> bytes:
    """LinePrimitive.points (z = 0) as wire bytes."""
    a = np.asarray(xy if isinstance(xy, np.ndarray) else list(xy), dtype=np.float64)
    a = a.reshape(-1, a.shape[-1] if a.size else 2)
    rec = np.empty(len(a), _POINT3)
    rec["tag"], rec["len"], rec["tx"], rec["ty"] = 0x2A, 18, 0x09, 0x11
    rec["x"], rec["y"] = a[:, 0], a[:, 1]
    return rec.tobytes()


def _poses_field(poses: np.ndarray) -> bytes:
    """PosesInFrame.poses of (x, y, yaw) rows as wire bytes (as `_pose_xy_yaw` sets them)."""
    rec = np.empty(len(poses), _POSE)
    rec["tag"], rec["len"] = 0x1A, 40
    rec["tp"], rec["lp"], rec["tx"], rec["ty"] = 0x0A, 18, 0x09, 0x11
    rec["to"], rec["lo"], rec["tz"], rec["tw"] = 0x12, 18, 0x19, 0x21
    rec["x"], rec["y"] = poses[:, 0], poses[:, 1]
    rec["qz"], rec["qw"] = np.sin(poses[:, 2] / 2.0), np.cos(poses[:, 2] / 2.0)
    return rec.tobytes()


def _line_bytes(xy: Iterable[Sequence[float]], color: Color, kind: int,
                thickness: float) -> bytes:
    head = LinePrimitive(type=kind, thickness=thickness, color=color)
    head.pose.orientation.w = 1.0
    return head.SerializeToString() + _points_field(xy)


def _line(xy: Iterable[Sequence[float]], color: Color, kind: int = LinePrimitive.LINE_STRIP,
          thickness: float = 0.3) -> LinePrimitive:
    return LinePrimitive.FromString(_line_bytes(xy, color, kind, thickness))


def _add_lines(entity: SceneEntity, lines: Sequence[np.ndarray], color: Color, kind: int,
               thickness: float) -> None:
    """entity.lines.append(_line(xy, ...)) for every xy of `lines`, in one parse."""
    head = _line_bytes([], color, kind, thickness)
    parts = []
    for xy in lines:
        body = head + _points_field(xy)
        parts += [b"\x5a", _varint(len(body)), body]  # SceneEntity.lines, field 11
    entity.MergeFromString(b"".join(parts))


def _text(entity: SceneEntity, x: float, y: float, text: str, color: Color) -> None:
    t = entity.texts.add(billboard=True, font_size=14.0, scale_invariant=True, color=color,
                         text=text)
    t.pose.position.x, t.pose.position.y, t.pose.position.z = x, y, 1.0
    t.pose.orientation.w = 1.0


def ellipses_xy(xy: np.ndarray, covs: np.ndarray, n: int = ELLIPSE_POINTS) -> np.ndarray:
    """The 95 % confidence ellipses of 2x2 position covariances (N, 2, 2) about centres (N, 2),
    as n points each: (N, n, 2)."""
    vals, vecs = np.linalg.eigh(covs)
    axes = np.sqrt(np.maximum(vals, 0.0) * CHI2_2DOF_95)  # (N, 2)
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    unit = np.stack([np.cos(a)[None, :] * axes[:, :1], np.sin(a)[None, :] * axes[:, 1:]], axis=1)
    return np.matmul(vecs, unit).transpose(0, 2, 1) + xy[:, None, :]


class Viz:
    """Feeds on a run's envelopes in order, returns the `viz/*` envelopes they give."""

    def __init__(self, world: Any | None, tick_ns: int, graph_period_ns: int,
                 tf_from_truth: bool = False) -> None:
        self.world, self.tick_ns, self.graph_period_ns = world, tick_ns, graph_period_ns
        self.tf_from_truth = tf_from_truth  # no SLAM in the run: base_link is the true pose
        self._seq: dict[str, int] = {}
        self._started = False
        self._last_truth_tick = -1
        self._last_graph_ns: int | None = None
        self._graph_msg: Any = None  # the graph, its patches applied (shared/graph_feed.py)
        self._ellipses: dict[int, bytes] = {}
        self._truth: Any = None  # the last sim/truth: the estimate's stamp's, in lockstep order

    def _next_seq(self, topic: str) -> int:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return seq

    def _out(self, topic: str, stamp_ns: int, proto: Any) -> Envelope:
        return Envelope(topic, stamp_ns, proto.SerializeToString(deterministic=True),
                        PUBLISHER, self._next_seq(topic))

    def feed(self, envs: Iterable[Envelope]) -> list[Envelope]:
        out: list[Envelope] = []
        for env in envs:
            if not self._started:
                self._started = True
                if self.world is not None:
                    out.append(self._scene(env.stamp_ns, [self._structures(env.stamp_ns)]))
            handler = _HANDLERS.get(env.topic)
            if handler is not None:
                out += handler(self, env)
        return out

    # -- poses ---------------------------------------------------------------------------------

    def _pose(self, stamp_ns: int, x: float, y: float, yaw: float) -> PoseInFrame:
        msg = PoseInFrame(frame_id=MAP)
        _set_stamp(msg, stamp_ns)
        _pose_xy_yaw(msg.pose, x, y, yaw)
        return msg

    def _truth(self, env: Envelope) -> list[Envelope]:
        tick = env.stamp_ns // self.tick_ns
        if tick == self._last_truth_tick:
            return []
        self._last_truth_tick = tick
        t = env.decode()
        self._truth = t
        out = [self._out(topics.VIZ_TRUTH, env.stamp_ns,
                         self._pose(env.stamp_ns, t.x_m, t.y_m, t.yaw_rad))]
        if self.tf_from_truth:
            out.append(self._tf(env.stamp_ns, t.x_m, t.y_m, t.yaw_rad))
        return out

    def _estimate(self, env: Envelope) -> list[Envelope]:
        p = env.decode()
        out = [self._out(topics.VIZ_ESTIMATE, env.stamp_ns,
                         self._pose(env.stamp_ns, p.x_m, p.y_m, p.yaw_rad)),
               self._tf(env.stamp_ns, p.x_m, p.y_m, p.yaw_rad)]
        if self._truth is not None:
            t = self._truth
            ex, ey = p.x_m - t.x_m, p.y_m - t.y_m
            det = float(np.linalg.det(np.asarray(p.covariance, dtype=float).reshape(3, 3)))
            err = EstimateError(error_m=math.hypot(ex, ey), error_x_m=ex, error_y_m=ey,
                                error_yaw_rad=math.remainder(p.yaw_rad - t.yaw_rad, 2 * math.pi),
                                uncertainty=float(np.cbrt(max(det, 0.0))))
            out.append(Envelope(topics.VIZ_ERROR, env.stamp_ns, err.encode(), PUBLISHER,
                                self._next_seq(topics.VIZ_ERROR)))
        return out

    def _tf(self, stamp_ns: int, x: float, y: float, yaw: float) -> Envelope:
        tf = FrameTransforms()
        for parent, child, xyyaw in ((MAP, BASE, (x, y, yaw)),
                                     (BASE, SONAR_FRAME, (0.0, 0.0, 0.0))):
            t = tf.transforms.add(parent_frame_id=parent, child_frame_id=child)
            _set_stamp(t, stamp_ns)
            t.translation.x, t.translation.y = xyyaw[0], xyyaw[1]
            t.rotation.z, t.rotation.w = math.sin(xyyaw[2] / 2), math.cos(xyyaw[2] / 2)
        return self._out(topics.VIZ_TF, stamp_ns, tf)

    # -- the scene -----------------------------------------------------------------------------

    def _entity(self, stamp_ns: int, name: str) -> SceneEntity:
        e = SceneEntity(frame_id=MAP, id=name)
        _set_stamp(e, stamp_ns)
        return e

    def _scene(self, stamp_ns: int, entities: list[SceneEntity]) -> Envelope:
        return self._out(topics.VIZ_SCENE, stamp_ns, SceneUpdate(entities=entities))

    def _structures(self, stamp_ns: int) -> SceneEntity:
        e = self._entity(stamp_ns, "structures")
        for shape in self.world.shapes():
            e.lines.append(_line(shape.exterior.coords, _STRUCTURE, thickness=0.2))
        return e

    def _goal(self, env: Envelope) -> list[Envelope]:
        g = env.decode()
        e = self._entity(env.stamp_ns, "goal")
        circle = [(g.x_m + g.tolerance_m * math.cos(a), g.y_m + g.tolerance_m * math.sin(a))
                  for a in np.linspace(0, 2 * math.pi, ELLIPSE_POINTS, endpoint=False)]
        e.lines.append(_line(circle, _GOAL, LinePrimitive.LINE_LOOP))
        _text(e, g.x_m, g.y_m, "goal", _GOAL)
        return [self._scene(env.stamp_ns, [e])]

    def _path(self, env: Envelope) -> list[Envelope]:
        p = env.decode()
        e = self._entity(env.stamp_ns, "path")
        e.metadata.add(key="replan", value=str(p.replan))
        e.metadata.add(key="kind", value=p.kind)
        e.metadata.add(key="trigger", value=p.trigger)
        if p.path:
            e.lines.append(_line(p.path, _PATH, thickness=0.5))
        return [self._scene(env.stamp_ns, [e])]

    def _candidates(self, env: Envelope) -> list[Envelope]:
        c = env.decode()
        e = self._entity(env.stamp_ns, "candidates")
        for i, cand in enumerate(c.candidates):
            chosen = i == c.chosen
            color = _CHOSEN if chosen else _CANDIDATE
            if cand.path:
                e.lines.append(_line(cand.path, color, thickness=0.35 if chosen else 0.2))
            _text(e, cand.waypoint[0], cand.waypoint[1],
                  f"{cand.kind} U={cand.utility:.1f}{' *' if chosen else ''}", color)
        return [self._scene(env.stamp_ns, [e])]

    def _graph(self, env: Envelope) -> list[Envelope]:
        try:
            self._graph_msg = graph_feed.follow(self._graph_msg, env)
        except MessageError:  # a patch after a gap (the live view drops the oldest messages
            self._graph_msg = None  # when it falls behind): wait for the next whole graph
        if self._graph_msg is None or (self._last_graph_ns is not None
                                       and env.stamp_ns - self._last_graph_ns
                                       < self.graph_period_ns):
            return []
        self._last_graph_ns = env.stamp_ns
        g = self._graph_msg
        poses = PosesInFrame(frame_id=MAP)
        _set_stamp(poses, env.stamp_ns)
        pose_rows = np.asarray(g.poses, dtype=float).reshape(-1, 3)
        poses.MergeFromString(_poses_field(pose_rows))
        changed = False
        lines = np.round(ellipses_xy(pose_rows[:, :2], np.asarray(
            g.covariances, dtype=float).reshape(-1, 3, 3)[:, :2, :2]), 2)
        for key, xy in zip(g.keys, lines, strict=True):
            changed |= self._ellipses.get(key) != xy.tobytes()
            self._ellipses[key] = xy.tobytes()
        out = [self._out(topics.VIZ_KEYFRAMES, env.stamp_ns, poses)]
        if changed:
            e = self._entity(env.stamp_ns, "ellipses")
            _add_lines(e, lines, _ELLIPSE, LinePrimitive.LINE_LOOP, thickness=0.1)
            out.append(self._scene(env.stamp_ns, [e]))
        return out


_HANDLERS = {
    topics.SIM_TRUTH: Viz._truth,
    topics.SLAM_POSE: Viz._estimate,
    topics.GOAL: Viz._goal,
    topics.PATH: Viz._path,
    topics.CANDIDATES: Viz._candidates,
    topics.SLAM_GRAPH: Viz._graph,
    topics.SLAM_GRAPH_PATCH: Viz._graph,
}


def viz_for(config: Any, services: Sequence[str]) -> Viz:
    """The Viz of a run that simulates a world."""
    from vmnav.shared.world import load_world

    world = load_world(config.mission.world) if "sim" in services else None
    return Viz(world, config.run.tick_ns, round(config.recorder.viz_graph_period_s * 1e9),
               tf_from_truth="slam" not in services)
