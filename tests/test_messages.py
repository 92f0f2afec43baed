"""Every topic's message round-trips, and its schema describes what it encodes."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from vmnav.shared import messages as m
from vmnav.shared import topics


def sample_messages() -> dict[str, object]:
    """One realistic message for every topic of docs/DESIGN.md's table."""
    cov = (0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01)
    grid = np.array([[-1, 0, 50, 100], [-1, -1, 10, 90], [0, 0, 0, 100]], dtype=np.int8)
    path = ((0.0, 0.0), (5.0, 1.0), (9.5, 2.0))
    return {
        topics.CLOCK: m.Clock(t_ns=100_000_000),
        topics.SIM_TRUTH: m.Truth(x_m=1.0, y_m=-2.0, yaw_rad=0.3, u_mps=1.2, v_mps=0.1,
                                  r_radps=0.01),
        topics.DVL: m.DvlSample(u_mps=1.21, v_mps=0.09),
        topics.IMU: m.ImuSample(yaw_rad=0.31, yaw_rate_radps=0.0),
        topics.SONAR: m.SonarImage(range_min_m=0.5, range_max_m=30.0, n_bins=3, n_beams=2,
                                   bearings_rad=(-1.1, 1.1), image=bytes(range(6))),
        topics.THRUST: m.Thrust(surge_n=100.0, sway_n=0.0, yaw_nm=-5.0),
        topics.SETPOINT: m.Setpoint(surge_mps=1.0, sway_mps=0.0, yaw_rate_radps=0.05),
        topics.PROGRESS: m.GuidanceProgress(remaining_m=4.5, done=False, path_end_xy=(9.5, 2.0)),
        topics.SLAM_POSE: m.PoseEstimate(x_m=1.0, y_m=2.0, yaw_rad=0.1, covariance=cov),
        topics.SLAM_GRAPH: m.PoseGraph(
            keys=(0, 1), stamps_ns=(0, 5_000_000_000), poses=((0, 0, 0), (3, 0, 0.1)),
            covariances=(cov, cov),
            factors=(m.Factor(kind="prior", keys=(0,), measurement=(0, 0, 0), covariance=cov),
                     m.Factor(kind="odometry", keys=(0, 1), measurement=(3, 0, 0.1),
                              covariance=cov)),
        ),
        topics.SLAM_GRAPH_PATCH: m.PoseGraph(
            keys=(1, 2), stamps_ns=(5_000_000_000, 8_000_000_000), poses=((3, 0, 0.1), (6, 0, 0.1)),
            covariances=(cov, cov), first_factor=2, loops_rejected=1,
            factors=(m.Factor(kind="odometry", keys=(1, 2), measurement=(3, 0, 0.0),
                              covariance=cov),),
        ),
        topics.SLAM_SCAN: m.KeyframeScan(5, 7, (3.0, 1.0, 0.5),
                                         np.array([[1, 2], [3, 4.5]], np.float32),
                                         np.array([200, 180], np.float32)),
        topics.SLAM_OCCUPANCY: m.OccupancyGrid(5, (-10.0, -20.0), 0.2, grid),
        topics.SLAM_OCCUPANCY_PATCH: m.OccupancyGrid(6, (-9.8, -20.0), 0.2, grid[:, 1:]),
        topics.VIRTUAL_MAP: m.VirtualMap(5, (-10.0, -20.0), 2.0, np.full((2, 3), 9.0),
                                         np.full((2, 3), 0.5), np.full((2, 3), 4.0)),
        topics.GOAL: m.Goal(x_m=100.0, y_m=50.0, tolerance_m=3.0),
        topics.CANDIDATES: m.Candidates(replan=1, strategy="vm", candidates=(
            m.Candidate(kind="sd", waypoint=(9.5, 2.0), heading_rad=0.2, path=path,
                        uncertainty=-12.0, length_m=10.0, utility=-18.0),)),
        topics.PATH: m.PlannedPath(replan=1, kind="sd", waypoint=(9.5, 2.0), path=path),
        topics.STATUS: m.MissionStatus(state="running", distance_m=12.0, distance_to_goal_m=80.0,
                                       goal_index=1),
        topics.timing("planner"): m.Timing(name="utility", wall_s=0.0012),
        topics.BENCH_BLOB: m.Blob(index=3, data=b"\x00\xff" * 8),
        **viz_samples(),
    }


def viz_samples() -> dict[str, object]:
    """The viz/* messages a short mission's inputs give (shared/viz.py)."""
    from vmnav.shared.bus import Envelope
    from vmnav.shared.viz import Viz
    from vmnav.shared.world import load_world

    cov = (0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01)
    path = ((0.0, 0.0), (5.0, 1.0), (9.5, 2.0))
    inputs = [
        (topics.SIM_TRUTH, m.Truth(x_m=1.0, y_m=-2.0, yaw_rad=0.3, u_mps=1.2, v_mps=0.1,
                                   r_radps=0.01)),
        (topics.SLAM_POSE, m.PoseEstimate(x_m=1.0, y_m=2.0, yaw_rad=0.1, covariance=cov)),
        (topics.SLAM_GRAPH, m.PoseGraph(keys=(0,), stamps_ns=(0,), poses=((0, 0, 0),),
                                        covariances=(cov,), factors=())),
        (topics.PATH, m.PlannedPath(replan=1, kind="sd", waypoint=(9.5, 2.0), path=path)),
    ]
    viz = Viz(load_world("marina"), 100_000_000, 0)
    outs = viz.feed([Envelope.wrap(t, 0, msg) for t, msg in inputs])
    return {e.topic: e.decode() for e in outs}


def test_every_topic_of_the_design_has_a_sample():
    assert set(topics.all_topics()) <= set(sample_messages())


@pytest.mark.parametrize("topic", list(sample_messages()))
def test_message_round_trips_byte_for_byte(topic):
    msg = sample_messages()[topic]
    data = msg.encode()
    back = topics.message_type(topic).decode(data)
    assert back.encode() == data


@pytest.mark.parametrize("topic", [t for t, msg in sample_messages().items()
                                   if isinstance(msg, m.JsonMessage)])
def test_json_payload_validates_against_its_schema(topic):
    msg = sample_messages()[topic]
    schema = msg.schema()
    assert (schema.encoding, schema.message_encoding) == ("jsonschema", "json")
    jsonschema.validate(json.loads(msg.encode()), json.loads(schema.data))


def test_json_schema_rejects_a_wrong_payload():
    schema = json.loads(m.Goal.schema().data)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"x_m": "north"}, schema)


def test_decode_of_garbage_is_a_message_error():
    with pytest.raises(m.MessageError):
        m.Goal.decode(b"{not json")
    with pytest.raises(m.MessageError):
        m.VirtualMap.decode(b"\xff\xff\xff")
    with pytest.raises(m.MessageError):
        m.Truth.decode(b"\xff\xff\xff")


@pytest.mark.parametrize("topic", [topics.SIM_TRUTH, topics.DVL, topics.IMU, topics.SONAR])
def test_sensor_messages_are_vmnav_protobuf_with_their_fields(topic):
    msg = sample_messages()[topic]
    schema = msg.schema()
    assert (schema.encoding, schema.message_encoding) == ("protobuf", "protobuf")
    assert schema.name == "vmnav." + type(msg).__name__
    back = type(msg).decode(msg.encode())
    assert back == msg  # every field, with its Python type (tuples stay tuples)


def test_sonar_is_recorded_as_a_raw_image_and_comes_back_byte_for_byte():
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    sonar = sample_messages()[topics.SONAR]
    stored, meta = m.SonarImage.to_record(sonar.encode(), 1_500_000_000)
    raw = RawImage.FromString(stored)
    assert (raw.width, raw.height, raw.encoding, raw.step) == (2, 3, "mono8", 2)
    assert raw.data == sonar.image and raw.timestamp.seconds == 1 and raw.frame_id == "sonar"
    assert m.SonarImage.record_schema().name == "foxglove.RawImage"
    assert m.SonarImage.from_record(stored, meta) == sonar.encode()


def test_sonar_payload_is_raw_bytes_not_base64():
    sonar = m.SonarImage(range_min_m=0.5, range_max_m=30.0, n_bins=150, n_beams=128,
                         bearings_rad=tuple(np.linspace(-1.1, 1.1, 128)),
                         image=bytes(150 * 128))
    assert len(sonar.encode()) < 150 * 128 + 128 * 8 + 64


def test_format_1_json_sensor_payloads_convert_to_the_new_encoding():
    old = json.dumps({"range_min_m": 0.5, "range_max_m": 30.0, "n_bins": 3, "n_beams": 2,
                      "bearings_rad": [-1.1, 1.1], "image": "AAECAwQF"}).encode()
    assert m.SonarImage.from_legacy_json(old) == sample_messages()[topics.SONAR].encode()
    truth = b'{"x_m":1.0,"y_m":-2.0,"yaw_rad":0.3,"u_mps":1.2,"v_mps":0.1,"r_radps":0.01,' \
            b'"collided":false}'
    assert m.Truth.from_legacy_json(truth) == sample_messages()[topics.SIM_TRUTH].encode()
    with pytest.raises(m.MessageError):
        m.Truth.from_legacy_json(b'{"x_m": 1.0, "depth_m": 3}')


def test_viz_topics_are_foxglove_schemas():
    samples = viz_samples()
    for topic, msg in samples.items():
        assert msg.schema().name.startswith("foxglove.") or topic == topics.VIZ_ERROR, topic
    assert set(samples) == {topics.VIZ_TRUTH, topics.VIZ_ESTIMATE, topics.VIZ_TF,
                            topics.VIZ_KEYFRAMES, topics.VIZ_SCENE, topics.VIZ_ERROR}
    err = samples[topics.VIZ_ERROR]  # the estimate (1, 2, 0.1) against the truth (1, -2, 0.3)
    assert (err.error_m, err.error_x_m, err.error_y_m) == pytest.approx((4.0, 0.0, 4.0))
    assert err.error_yaw_rad == pytest.approx(-0.2)
    assert err.uncertainty == pytest.approx((0.1 * 0.1 * 0.01) ** (1 / 3))


def test_virtual_map_keeps_covariances_and_log_det():
    vm = sample_messages()[topics.VIRTUAL_MAP]
    back = m.VirtualMap.decode(vm.encode())
    np.testing.assert_array_equal(back.cov_xy, vm.cov_xy)
    np.testing.assert_allclose(back.logdet, np.log(9.0 * 4.0 - 0.25))


def test_keyframe_scan_names_its_keyframe_and_pose():
    scan = m.KeyframeScan.decode(sample_messages()[topics.SLAM_SCAN].encode())
    assert scan.key == 7
    np.testing.assert_allclose(scan.pose, (3.0, 1.0, 0.5), atol=1e-12)
    np.testing.assert_array_equal(scan.points_xy, [[1, 2], [3, 4.5]])


def test_unknown_topic_names_the_known_ones():
    with pytest.raises(topics.UnknownTopicError, match="sensors/dvl"):
        topics.message_type("sensors/gps")


@pytest.mark.parametrize(("pattern", "topic", "expected"), [
    ("**", "sensors/dvl", True), ("sensors/*", "sensors/dvl", True),
    ("sensors/*", "sim/truth", False), ("*/timing", "planner/timing", True),
    ("sim/truth", "sim/truth/x", False), ("**/timing", "a/b/timing", True),
])
def test_topic_patterns_follow_zenoh_rules(pattern, topic, expected):
    assert topics.matches(pattern, topic) is expected


def test_views_written_as_wire_bytes_equal_the_messages_built_field_by_field():
    # shared/viz.py writes runs of points and poses as protobuf wire bytes; what it parses
    # must be the message the Python API builds, to the byte, zeros and negative zeros included
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity

    from vmnav.shared import viz

    rng = np.random.default_rng(3)
    xy = np.round(rng.normal(0.0, 50.0, (30, 2)), 2)
    xy[:4] = [[0.0, 0.0], [-0.0, 1.0], [2.0, -0.0], [1e300, -1e-300]]
    color = Color(r=0.2, g=0.4, b=0.6, a=1.0)
    built = LinePrimitive(type=LinePrimitive.LINE_LOOP, thickness=0.1, color=color,
                          points=[Point3(x=float(x), y=float(y), z=0.0) for x, y in xy])
    built.pose.orientation.w = 1.0
    line = viz._line(xy, color, LinePrimitive.LINE_LOOP, 0.1)
    assert line == built
    assert line.SerializeToString(deterministic=True) == built.SerializeToString(
        deterministic=True)
    entity, by_api = SceneEntity(id="e"), SceneEntity(id="e")
    viz._add_lines(entity, [xy, xy[:3], xy[:0]], color, LinePrimitive.LINE_LOOP, 0.1)
    for part in (xy, xy[:3], xy[:0]):
        by_api.lines.append(viz._line(part.tolist(), color, LinePrimitive.LINE_LOOP, 0.1))
    assert entity.SerializeToString(deterministic=True) == by_api.SerializeToString(
        deterministic=True)
    poses = np.column_stack([xy, rng.uniform(-np.pi, np.pi, len(xy))])
    poses[0, 2], poses[1, 2] = 0.0, np.pi
    fast, slow = PosesInFrame(frame_id="map"), PosesInFrame(frame_id="map")
    fast.MergeFromString(viz._poses_field(poses))
    for x, y, yaw in poses.tolist():
        m._pose_xy_yaw(slow.poses.add(), x, y, yaw)
    assert fast.SerializeToString(deterministic=True) == slow.SerializeToString(
        deterministic=True)
