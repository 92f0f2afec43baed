"""Typed messages for every topic of docs/DESIGN.md, each with its schema beside it.

Two kinds of message:

* `JsonMessage` subclasses are frozen pydantic models. Their schema is JSON Schema generated from
  the model, their encoding JSON (`model_dump_json`, fields in declaration order, so the bytes are
  a pure function of the values). Bytes fields are base64 strings with `contentEncoding: base64`, as
  Foxglove expects.
* `ProtoMessage` subclasses are dataclasses that convert to one of Foxglove's well-known protobuf
  schemas (`foxglove.Grid`, `foxglove.PointCloud`, ...), so Foxglove shows them with no hand work.
  Their schema is the FileDescriptorSet of that protobuf message; encoding is deterministic
  protobuf serialization.

Units are in field names (`_m`, `_mps`, `_rad`, `_ns`); frames are `map` (ENU, yaw counter-clockwise
from +x) and `base_link` (x forward, y left).
"""

from __future__ import annotations

import base64
import dataclasses
import json
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cache
from typing import Annotated, Any, ClassVar, Literal, NamedTuple, Self

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from pydantic import BaseModel, BeforeValidator, ConfigDict, PlainSerializer, WithJsonSchema

from vmnav.shared.errors import VmnavError
from vmnav.shared.protostruct import proto_struct

JSON = "json"
PROTOBUF = "protobuf"
JSONSCHEMA = "jsonschema"


class MessageError(VmnavError):
    """A payload does not decode as the message its topic carries."""


class Schema(NamedTuple):
    """What an MCAP channel needs to describe its messages to a generic reader."""

    name: str
    encoding: str  # MCAP schema encoding: "jsonschema" or "protobuf"
    data: bytes
    message_encoding: str  # MCAP message encoding: "json" or "protobuf"


def _b64decode(value: Any) -> Any:
    return base64.b64decode(value) if isinstance(value, str) else value


B64Bytes = Annotated[
    bytes,
    BeforeValidator(_b64decode),
    PlainSerializer(lambda b: base64.b64encode(b).decode("ascii"), return_type=str),
    WithJsonSchema({"type": "string", "contentEncoding": "base64"}),
]
"""Raw bytes carried in JSON as base64, the way Foxglove's JSON decoder reads `bytes`."""


class _Recorded:
    """How a message is stored in a recording: by default exactly as it travels on the bus."""

    @classmethod
    def schema(cls) -> Schema:
        raise NotImplementedError

    @classmethod
    def record_schema(cls) -> Schema:
        """The schema a recording stores the message with."""
        return cls.schema()

    @classmethod
    def to_record(cls, payload: bytes, stamp_ns: int) -> tuple[bytes, dict[str, str]]:
        """(stored payload, the channel metadata it needs) of a bus payload."""
        return payload, {}

    @classmethod
    def from_record(cls, data: bytes, metadata: dict[str, str]) -> bytes:
        """The bus payload of a stored payload and its channel's metadata."""
        return data


class JsonMessage(_Recorded, BaseModel):
    """A message encoded as JSON and described by JSON Schema."""

    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="strings")
    SCHEMA_NAME: ClassVar[str]

    @classmethod
    def schema(cls) -> Schema:
        return _json_schema(cls)

    def encode(self) -> bytes:
        return self.model_dump_json().encode()

    @classmethod
    def decode(cls, data: bytes) -> Self:
        try:
            return cls.model_validate_json(data)
        except ValueError as exc:
            raise MessageError(f"payload is not a valid {cls.SCHEMA_NAME}: {exc}") from exc


@cache
def _json_schema(cls: type[JsonMessage]) -> Schema:
    body = cls.model_json_schema()
    body["title"] = cls.SCHEMA_NAME
    data = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    return Schema(cls.SCHEMA_NAME, JSONSCHEMA, data, JSON)


class ProtoMessage(_Recorded):
    """A message carried as protobuf: one of Foxglove's well-known schemas, or vmnav's own
    (`shared/protostruct.py`)."""

    PROTO: ClassVar[Any]

    @classmethod
    def schema(cls) -> Schema:
        return _proto_schema(cls.PROTO)

    def to_proto(self) -> Any:
        raise NotImplementedError

    @classmethod
    def from_proto(cls, proto: Any) -> Self:
        raise NotImplementedError

    def encode(self) -> bytes:
        return self.to_proto().SerializeToString(deterministic=True)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        proto = cls.PROTO()
        try:
            proto.ParseFromString(data)
        except Exception as exc:  # protobuf raises DecodeError, a bare Exception subclass
            raise MessageError(f"payload is not a valid {cls.PROTO.DESCRIPTOR.full_name}") from exc
        return cls.from_proto(proto)

    @classmethod
    def from_legacy_json(cls, data: bytes) -> bytes:
        """The payload of a message that recordings of format 1 stored as JSON (the same field
        names; bytes as base64)."""
        try:
            values = json.loads(data)
            for f in dataclasses.fields(cls):  # type: ignore[arg-type]
                if f.type in ("bytes", bytes) and isinstance(values.get(f.name), str):
                    values[f.name] = base64.b64decode(values[f.name])
            return cls(**values).encode()
        except (ValueError, TypeError) as exc:
            raise MessageError(f"old JSON payload is not a valid {cls.__name__}: {exc}") from exc


@cache
def _proto_schema(proto_cls: Any) -> Schema:
    # only a process that writes a recording needs it: a fifth of a second less to start the others
    from mcap_protobuf.schema import build_file_descriptor_set

    fds = build_file_descriptor_set(proto_cls).SerializeToString(deterministic=True)
    return Schema(proto_cls.DESCRIPTOR.full_name, PROTOBUF, fds, PROTOBUF)


Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]  # row-major 3x3


# ---------------------------------------------------------------------------------------------
# Sim and sensors


class Clock(JsonMessage):
    """Tick time of the lockstep clock master."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Clock"
    t_ns: int


@proto_struct("vmnav.Truth")
class Truth(ProtoMessage):
    """Ground-truth pose in `map` and body-frame velocity. Never an input to SLAM."""

    x_m: float
    y_m: float
    yaw_rad: float
    u_mps: float  # surge
    v_mps: float  # sway
    r_radps: float  # yaw rate
    collided: bool = False  # the vehicle has hit a structure (it then stays where it hit)


@proto_struct("vmnav.DvlSample")
class DvlSample(ProtoMessage):
    """Doppler velocity log: body-frame velocity over ground."""

    u_mps: float
    v_mps: float


@proto_struct("vmnav.ImuSample")
class ImuSample(ProtoMessage):
    """Heading (yaw in `map`) and yaw rate from the IMU / AHRS."""

    yaw_rad: float
    yaw_rate_radps: float


SONAR_FRAME = "sonar"  # the sonar's frame: base_link's, the sonar sits at the vehicle's origin


@proto_struct("vmnav.SonarImage")
class SonarImage(ProtoMessage):
    """Polar intensity image of a forward-looking imaging sonar.

    `image` holds `n_bins * n_beams` uint8 intensities, row-major: row i is range bin i
    (range_min_m + (i + 0.5) * bin size), column j is beam j with bearing `bearings_rad[j]`
    (counter-clockwise from the bow, so positive bearings look to port).

    On the bus it is `vmnav.SonarImage` (protobuf, the image as raw bytes). A recording stores it
    as a `foxglove.RawImage` (mono8, width n_beams, height n_bins), which Foxglove's image panel
    shows, and keeps the geometry (ranges, bearings) in the channel's metadata: see
    `to_record` / `from_record`.
    """

    range_min_m: float
    range_max_m: float
    n_bins: int
    n_beams: int
    bearings_rad: tuple[float, ...]
    image: bytes

    def as_array(self) -> np.ndarray:
        return np.frombuffer(self.image, dtype=np.uint8).reshape(self.n_bins, self.n_beams)

    @classmethod
    def record_schema(cls) -> Schema:
        return _proto_schema(RawImage)

    @classmethod
    def to_record(cls, payload: bytes, stamp_ns: int) -> tuple[bytes, dict[str, str]]:
        """(RawImage payload, channel metadata with the geometry) of a bus payload."""
        msg = cls.decode(payload)
        raw = RawImage(frame_id=SONAR_FRAME, width=msg.n_beams, height=msg.n_bins,
                       encoding="mono8", step=msg.n_beams, data=msg.image)
        _set_stamp(raw, stamp_ns)
        geometry = {"range_min_m": msg.range_min_m, "range_max_m": msg.range_max_m,
                    "bearings_rad": list(msg.bearings_rad)}
        return raw.SerializeToString(deterministic=True), {
            SONAR_GEOMETRY_KEY: json.dumps(geometry, separators=(",", ":"))}

    @classmethod
    def from_record(cls, data: bytes, metadata: dict[str, str]) -> bytes:
        """The bus payload of a recorded RawImage and its channel's geometry."""
        raw = RawImage()
        try:
            raw.ParseFromString(data)
            geometry = json.loads(metadata[SONAR_GEOMETRY_KEY])
        except Exception as exc:  # DecodeError, KeyError, JSONDecodeError
            raise MessageError(f"recorded sonar image does not decode: {exc!r}") from exc
        return cls(range_min_m=geometry["range_min_m"], range_max_m=geometry["range_max_m"],
                   n_bins=raw.height, n_beams=raw.width,
                   bearings_rad=tuple(geometry["bearings_rad"]), image=raw.data).encode()


SONAR_GEOMETRY_KEY = "vmnav.sonar_geometry"


# ---------------------------------------------------------------------------------------------
# Control


class Thrust(JsonMessage):
    """Generalized forces on the vehicle in `base_link`."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Thrust"
    surge_n: float
    sway_n: float
    yaw_nm: float


class Setpoint(JsonMessage):
    """Velocity set-point from guidance to the velocity controllers."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Setpoint"
    surge_mps: float
    sway_mps: float
    yaw_rate_radps: float


class GuidanceProgress(JsonMessage):
    """How far guidance has got along the path it follows, every tick it steers: `done` when
    the vehicle is at the path's end (within the goal tolerance), `path_end_xy` that end."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.GuidanceProgress"
    remaining_m: float
    done: bool
    path_end_xy: tuple[float, float]


# ---------------------------------------------------------------------------------------------
# SLAM


class PoseEstimate(JsonMessage):
    """Current pose estimate in `map` with its 3x3 marginal covariance (x, y, yaw), row-major."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.PoseEstimate"
    x_m: float
    y_m: float
    yaw_rad: float
    covariance: Mat3


class Factor(JsonMessage):
    """One factor of the SLAM graph: enough to rebuild it exactly in GTSAM.

    kind: "prior" (one key), "odometry", "icp" (sequential scan match) or "loop" (two keys).
    measurement: (x, y, yaw) of the prior pose, or of the relative pose key[0] -> key[1].
    covariance: row-major 3x3 noise covariance of the measurement.
    With `slam.ahrs_bias_factors`, also "ahrs" (one key: keyframe k's heading plus its AHRS
    bias is measurement[0]) and "bias" (one key: the bias's prior; two: its Gauss-Markov link,
    phi = measurement[0]); for these 1-D kinds covariance[0] is the variance, the rest 0
    (services/slam/ahrs.py).
    """

    SCHEMA_NAME: ClassVar[str] = "vmnav.Factor"
    kind: Literal["prior", "odometry", "icp", "loop", "ahrs", "bias"]
    keys: tuple[int, ...]
    measurement: Vec3
    covariance: Mat3
    robust: str = ""  # "" for Gaussian, else the robust kernel, e.g. "cauchy:1.0"


class PoseGraph(JsonMessage):
    """All keyframes (key, stamp, pose in `map`, marginal covariance) and every factor.

    On `slam/graph_patch` (shared/graph_feed.py) the same fields carry what changed since the
    previous graph message: the keyframes that are new or whose pose or marginal changed, in key
    order, and the factors added since, the first of them at index `first_factor` of the whole
    graph's factors (which only grow). A whole graph has `first_factor` 0."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.PoseGraph"
    keys: tuple[int, ...]
    stamps_ns: tuple[int, ...]
    poses: tuple[Vec3, ...]
    covariances: tuple[Mat3, ...]
    factors: tuple[Factor, ...]
    loops_rejected: int = 0  # loop matches turned down: ambiguous, or left out by PCM
    first_factor: int = 0

    def patched(self, patch: PoseGraph) -> PoseGraph:
        """This graph with `patch` (a `slam/graph_patch` message) applied: its keyframes
        replace the ones of the same key, the new ones (keys beyond the last) follow in order,
        its factors are appended. The result is a new whole graph, equal to the one the sender
        would have sent whole."""
        if patch.first_factor != len(self.factors):
            raise MessageError(f"a graph patch whose factors start at {patch.first_factor} "
                               f"cannot follow a graph of {len(self.factors)} factors (a "
                               "message between them was lost)")
        index = {k: i for i, k in enumerate(self.keys)}
        keys, stamps = list(self.keys), list(self.stamps_ns)
        poses, covs = list(self.poses), list(self.covariances)
        last = self.keys[-1] if self.keys else None
        for k, t, p, c in zip(patch.keys, patch.stamps_ns, patch.poses, patch.covariances,
                              strict=True):
            i = index.get(k)
            if i is not None:
                stamps[i], poses[i], covs[i] = t, p, c
                continue
            if last is not None and k <= last:
                raise MessageError(f"a graph patch adds keyframe {k}, not after the last "
                                   f"keyframe {last}")
            keys.append(k), stamps.append(t), poses.append(p), covs.append(c)
            last = k
        # validated fields both sides: construct without validating them again
        return PoseGraph.model_construct(
            keys=tuple(keys), stamps_ns=tuple(stamps), poses=tuple(poses),
            covariances=tuple(covs), factors=self.factors + patch.factors,
            loops_rejected=patch.loops_rejected, first_factor=0)

    def patch_since(self, previous: PoseGraph) -> PoseGraph:
        """The `slam/graph_patch` message that turns `previous` into this graph
        (`previous.patched(...)` equals it): the keyframes new or changed since, the factors
        added since. `previous`'s factors must be the first of this graph's."""
        before = {k: (t, p, c) for k, t, p, c in zip(previous.keys, previous.stamps_ns,
                                                     previous.poses, previous.covariances,
                                                     strict=True)}
        rows = [(k, t, p, c) for k, t, p, c in zip(self.keys, self.stamps_ns, self.poses,
                                                   self.covariances, strict=True)
                if before.get(k) != (t, p, c)]
        n = len(previous.factors)
        return PoseGraph.model_construct(
            keys=tuple(r[0] for r in rows), stamps_ns=tuple(r[1] for r in rows),
            poses=tuple(r[2] for r in rows), covariances=tuple(r[3] for r in rows),
            factors=self.factors[n:], loops_rejected=self.loops_rejected, first_factor=n)


def _packed_fields(names: tuple[str, ...], numeric_type: int, size: int) -> list[Any]:
    return [
        PackedElementField(name=n, offset=i * size, type=numeric_type) for i, n in enumerate(names)
    ]


def _pose_xy_yaw(proto_pose: Any, x: float, y: float, yaw: float) -> None:
    proto_pose.position.x, proto_pose.position.y, proto_pose.position.z = x, y, 0.0
    proto_pose.orientation.z = float(np.sin(yaw / 2.0))
    proto_pose.orientation.w = float(np.cos(yaw / 2.0))


def _yaw_of(proto_pose: Any) -> float:
    q = proto_pose.orientation
    return float(2.0 * np.arctan2(q.z, q.w)) if (q.z or q.w) else 0.0


def _set_stamp(proto: Any, stamp_ns: int) -> None:
    proto.timestamp.seconds, proto.timestamp.nanos = divmod(stamp_ns, 1_000_000_000)


def _stamp_of(proto: Any) -> int:
    return proto.timestamp.seconds * 1_000_000_000 + proto.timestamp.nanos


@dataclass(frozen=True, eq=False)
class KeyframeScan(ProtoMessage):
    """A keyframe's sonar feature points (x, y in the keyframe's frame) as a Foxglove PointCloud.

    The cloud's pose is the keyframe pose in `map` at publication, so Foxglove draws it in place.
    Each point carries the keyframe key, so the cloud names its keyframe without a side channel.
    """

    PROTO: ClassVar[Any] = PointCloud
    stamp_ns: int
    key: int
    pose: Vec3
    points_xy: np.ndarray  # (N, 2) float32, metres, keyframe frame
    intensity: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (N,)

    _FIELDS: ClassVar[tuple[str, ...]] = ("x", "y", "intensity")

    def to_proto(self) -> Any:
        pts = np.asarray(self.points_xy, dtype=np.float32).reshape(-1, 2)
        inten = np.asarray(self.intensity, dtype=np.float32)
        if inten.size == 0:
            inten = np.zeros(len(pts), np.float32)
        rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("i", "<f4"), ("k", "<u4")])
        rec["x"], rec["y"], rec["i"], rec["k"] = pts[:, 0], pts[:, 1], inten, self.key
        msg = PointCloud(frame_id="map", point_stride=16, data=rec.tobytes())
        _set_stamp(msg, self.stamp_ns)
        _pose_xy_yaw(msg.pose, *self.pose)
        msg.fields.extend(_packed_fields(self._FIELDS, PackedElementField.FLOAT32, 4))
        msg.fields.append(PackedElementField(name="key", offset=12, type=PackedElementField.UINT32))
        return msg

    @classmethod
    def from_proto(cls, proto: Any) -> Self:
        rec = np.frombuffer(
            proto.data, dtype=[("x", "<f4"), ("y", "<f4"), ("i", "<f4"), ("k", "<u4")]
        )
        key = int(rec["k"][0]) if len(rec) else -1
        pose = (proto.pose.position.x, proto.pose.position.y, _yaw_of(proto.pose))
        pts = np.stack([rec["x"], rec["y"]], axis=1).astype(np.float32)
        return cls(_stamp_of(proto), key, pose, pts, rec["i"].astype(np.float32))


@dataclass(frozen=True, eq=False)
class OccupancyGrid(ProtoMessage):
    """Occupancy grid in `map` as a Foxglove Grid with one int8 field `occupancy`: the
    probability of occupancy in percent (0..100), -1 where nothing was observed (ROS convention).

    Cell (row i, column j) covers x in origin_x + [j, j+1) * resolution, y likewise with i.
    """

    PROTO: ClassVar[Any] = Grid
    stamp_ns: int
    origin_xy: tuple[float, float]
    resolution_m: float
    occupancy: np.ndarray  # (rows, cols) int8

    def to_proto(self) -> Any:
        grid = np.ascontiguousarray(self.occupancy, dtype=np.int8)
        rows, cols = grid.shape
        msg = Grid(frame_id="map", column_count=cols, cell_size=_vec2(self.resolution_m),
                   cell_stride=1, row_stride=cols, data=grid.tobytes())
        _set_stamp(msg, self.stamp_ns)
        _pose_xy_yaw(msg.pose, self.origin_xy[0], self.origin_xy[1], 0.0)
        msg.fields.extend(_packed_fields(("occupancy",), PackedElementField.INT8, 1))
        return msg

    @classmethod
    def from_proto(cls, proto: Any) -> Self:
        cols = proto.column_count
        data = np.frombuffer(proto.data, dtype=np.int8)
        grid = data.reshape(-1, cols) if cols else data.reshape(0, 0)
        origin = (proto.pose.position.x, proto.pose.position.y)
        return cls(_stamp_of(proto), origin, proto.cell_size.x, grid.copy())

    def patched(self, patch: OccupancyGrid) -> OccupancyGrid:
        """This grid with `patch` written over it, grown to cover both, stamped as the patch.

        A patch (`slam/occupancy_patch`) is a window of the grid on the same cell lattice: every
        cell that changed since the previous message lies inside it with its new value, and
        every other cell of it is -1 (a cell once observed never becomes unknown again, so -1
        cannot be a change). Patches written before that rule hold every cell of the window,
        and read the same way: their -1 cells were unknown before them too. An empty patch
        (no cell changed) leaves the cells as they are. The result is a new grid: a grid once
        received is never changed."""
        if patch.occupancy.size == 0:
            return dataclasses.replace(self, stamp_ns=patch.stamp_ns)
        if self.occupancy.size == 0:
            return patch
        res = self.resolution_m
        if abs(patch.resolution_m - res) > 1e-9 * res:
            raise MessageError(f"an occupancy patch of {patch.resolution_m} m cells cannot "
                               f"update a grid of {res} m cells")
        c0, r0 = (int(round((p - o) / res)) for p, o in zip(patch.origin_xy, self.origin_xy,
                                                              strict=True))
        (rows, cols), (prow, pcol) = self.occupancy.shape, patch.occupancy.shape
        lo_r, lo_c = min(0, r0), min(0, c0)
        hi_r, hi_c = max(rows, r0 + prow), max(cols, c0 + pcol)
        grid = np.full((hi_r - lo_r, hi_c - lo_c), -1, np.int8)
        grid[-lo_r:rows - lo_r, -lo_c:cols - lo_c] = self.occupancy
        np.copyto(grid[r0 - lo_r:r0 - lo_r + prow, c0 - lo_c:c0 - lo_c + pcol], patch.occupancy,
                  where=patch.occupancy != -1)
        # where the grid grows, its edge is the patch's: origins copied, never recomputed
        origin = (patch.origin_xy[0] if c0 < 0 else self.origin_xy[0],
                  patch.origin_xy[1] if r0 < 0 else self.origin_xy[1])
        return OccupancyGrid(patch.stamp_ns, origin, res, grid)


def _vec2(size: float) -> Any:
    from foxglove_schemas_protobuf.Vector2_pb2 import Vector2

    return Vector2(x=size, y=size)


@dataclass(frozen=True, eq=False)
class VirtualMap(ProtoMessage):
    """The virtual map: per coarse cell the 2x2 position covariance and its log determinant, and
    the cell's class (0 free, 1 occupied, -1 unknown).

    A Foxglove Grid with float64 fields `xx`, `xy`, `yy`, `logdet`, `class` (colour it by
    `logdet`). Rows run along +y from origin_xy, columns along +x.
    """

    PROTO: ClassVar[Any] = Grid
    stamp_ns: int
    origin_xy: tuple[float, float]
    resolution_m: float
    cov_xx: np.ndarray  # (rows, cols) float64, m^2
    cov_xy: np.ndarray
    cov_yy: np.ndarray
    classes: np.ndarray | None = None  # (rows, cols) int8

    _FIELDS: ClassVar[tuple[str, ...]] = ("xx", "xy", "yy", "logdet", "class")

    @property
    def logdet(self) -> np.ndarray:
        return np.log(self.cov_xx * self.cov_yy - self.cov_xy**2)

    def cell_classes(self) -> np.ndarray:
        if self.classes is None:
            return np.full(np.shape(self.cov_xx), -1, np.int8)
        return self.classes

    def to_proto(self) -> Any:
        rows, cols = np.shape(self.cov_xx)
        cells = np.stack([self.cov_xx, self.cov_xy, self.cov_yy, self.logdet,
                          self.cell_classes().astype(np.float64)], axis=-1)
        cells = np.ascontiguousarray(cells, dtype="<f8")
        msg = Grid(frame_id="map", column_count=cols, cell_size=_vec2(self.resolution_m),
                   cell_stride=40, row_stride=40 * cols, data=cells.tobytes())
        _set_stamp(msg, self.stamp_ns)
        _pose_xy_yaw(msg.pose, self.origin_xy[0], self.origin_xy[1], 0.0)
        msg.fields.extend(_packed_fields(self._FIELDS, PackedElementField.FLOAT64, 8))
        return msg

    @classmethod
    def from_proto(cls, proto: Any) -> Self:
        cols = proto.column_count
        cells = np.frombuffer(proto.data, dtype="<f8").reshape(-1, cols, 5)
        origin = (proto.pose.position.x, proto.pose.position.y)
        xx, xy, yy = (cells[..., i].copy() for i in range(3))
        return cls(_stamp_of(proto), origin, proto.cell_size.x, xx, xy, yy,
                   cells[..., 4].astype(np.int8))


# ---------------------------------------------------------------------------------------------
# Mission and planner


class Goal(JsonMessage):
    """Mission goal in `map`."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Goal"
    x_m: float
    y_m: float
    tolerance_m: float


class Candidate(JsonMessage):
    """One candidate path of a replan with its utility terms (paper Eq. 7)."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Candidate"
    kind: Literal["sd", "pr", "search"]  # search: the utility search's path (planner/search.py)
    waypoint: tuple[float, float]
    heading_rad: float
    path: tuple[tuple[float, float], ...]
    # sum of log det Sigma_v: over the crossed cells (vm; vm-rel: relative), all cells (em)
    uncertainty: float
    length_m: float
    utility: float


class Candidates(JsonMessage):
    """Every candidate of one replan."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Candidates"
    replan: int
    strategy: str
    candidates: tuple[Candidate, ...]
    chosen: int = 0  # index of the candidate the strategy chose


class PlannedPath(JsonMessage):
    """The chosen path of one replan, in `map`: what the vehicle follows, up to the action's
    waypoint. `final`: the waypoint is the goal. Kind "none" with a `reason`: the planner cannot
    go on, and the mission fails."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.PlannedPath"
    replan: int
    kind: Literal["sd", "pr", "search", "route", "none"]
    waypoint: tuple[float, float]
    path: tuple[tuple[float, float], ...]
    final: bool = False
    reason: str = ""
    trigger: str = ""  # why this replan: "start", "waypoint" (reached) or "blocked" (new obstacle)
    failure: str = ""  # kind "none": the failure's code, e.g. "no_path" (planner/failures.py)


class MissionState(StrEnum):
    """Where a mission is: starting (no estimate yet), running, then reached (its last goal) or
    failed; the last two are terminal: the run ends after the tick that publishes one."""

    STARTING = "starting"
    RUNNING = "running"
    REACHED = "reached"
    FAILED = "failed"

    @property
    def terminal(self) -> bool:
        return self in (MissionState.REACHED, MissionState.FAILED)


class MissionStatus(JsonMessage):
    """The mission supervisor's view of the run, every tick. `state` reads as a plain string
    equal to a `MissionState` value."""

    model_config = ConfigDict(JsonMessage.model_config, use_enum_values=True)
    SCHEMA_NAME: ClassVar[str] = "vmnav.MissionStatus"
    state: Annotated[MissionState, WithJsonSchema(
        {"enum": [s.value for s in MissionState], "title": "State", "type": "string"})]
    distance_m: float
    distance_to_goal_m: float
    reason: str = ""
    uncertainty: float = -1.0  # det(Sigma_x)^(1/3) of the estimate steered on; -1: none
    goal_index: int = 0  # the goal headed for, in the mission's sequence of goals (0: the first)

    @property
    def terminal(self) -> bool:
        return MissionState(self.state).terminal


class Timing(JsonMessage):
    """Wall-clock seconds of one expensive step. The only payload that is not deterministic."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Timing"
    name: str
    wall_s: float


class EstimateError(JsonMessage):
    """The estimate against the truth at its stamp, for plotting (`viz/error`, shared/viz.py):
    position error, its components, the heading error, and det(Sigma_x)^(1/3) of the estimate's
    covariance. Derived by the recorder and the live server; no service consumes it."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.EstimateError"
    error_m: float
    error_x_m: float
    error_y_m: float
    error_yaw_rad: float
    uncertainty: float


class FoxgloveView(ProtoMessage):
    """A message in one of Foxglove's schemas, made for viewers (`shared/viz.py`): `proto` is the
    Foxglove protobuf message itself."""

    def __init__(self, proto: Any) -> None:
        self.proto = proto

    def to_proto(self) -> Any:
        return self.proto

    @classmethod
    def from_proto(cls, proto: Any) -> Self:
        return cls(proto)


def _view(proto_cls: Any) -> type[FoxgloveView]:
    return type(proto_cls.DESCRIPTOR.name, (FoxgloveView,), {"PROTO": proto_cls})


PoseInFrameView = _view(PoseInFrame)
PosesInFrameView = _view(PosesInFrame)
FrameTransformsView = _view(FrameTransforms)
SceneUpdateView = _view(SceneUpdate)


class Blob(JsonMessage):
    """Opaque bytes, for bus benchmarks and tests."""

    SCHEMA_NAME: ClassVar[str] = "vmnav.Blob"
    index: int
    data: B64Bytes
