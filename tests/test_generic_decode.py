"""Every channel of a recording decodes with a generic reader: mcap and its protobuf decoder,
foxglove-schemas-protobuf for Foxglove's schemas, Python's json and the channel's own JSON
Schema. The decoding runs in a fresh interpreter that never imports vmnav."""

from __future__ import annotations

import json
import subprocess
import sys

from vmnav.services.recorder.core import Recorder
from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.config import load_config
from vmnav.shared.recording import RecordingWriter
from vmnav.shared.runs import launch
from vmnav.shared.viz import viz_for
from vmnav.shared.wiring import graph

from .conftest import toy_config, toy_run
from .test_messages import sample_messages

GENERIC_READER = r'''
import importlib, json, sys
import jsonschema
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json" or schema is None or schema.encoding != "jsonschema":
            return None
        body = json.loads(schema.data)

        def decode(data):
            value = json.loads(data)
            jsonschema.validate(value, body)
            return value
        return decode


def foxglove_class(name):
    """foxglove.X -> foxglove_schemas_protobuf.X_pb2.X"""
    short = name.split(".", 1)[1]
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2"), short)


counts, scene, sonar = {}, {}, []
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), JsonDecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        if channel.message_encoding == "protobuf":
            assert decoded.DESCRIPTOR.full_name == schema.name  # all-zero fields: 0 bytes
            if schema.name.startswith("foxglove."):
                native = foxglove_class(schema.name).FromString(message.data)
                assert native.SerializeToString() == decoded.SerializeToString()
        else:
            assert isinstance(decoded, dict) and decoded
        if schema.name == "foxglove.SceneUpdate":
            for e in decoded.entities:
                scene[e.id] = [[[p.x, p.y] for p in line.points] for line in e.lines]
        if channel.topic == "/sensors/sonar":
            sonar.append([decoded.width, decoded.height, decoded.encoding, len(decoded.data),
                          json.loads(channel.metadata["vmnav.sonar_geometry"])["range_max_m"]])
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
assert not any(m == "vmnav" or m.startswith("vmnav.") for m in sys.modules), "vmnav imported"
print(json.dumps({"counts": counts, "scene": scene, "sonar": sonar}))
'''


def _decode_generically(path) -> dict:
    proc = subprocess.run([sys.executable, "-c", GENERIC_READER, str(path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_a_recording_of_every_topic_decodes_without_vmnav(tmp_path):
    path = tmp_path / "every-topic.mcap"
    writer = RecordingWriter(path, {"vmnav.run": {"seed": "0"}})
    for i, (topic, msg) in enumerate(sample_messages().items()):
        writer.write(Envelope(topic, 1000 + i, msg.encode(), "test", 0))
    writer.close()
    counts = _decode_generically(path)["counts"]
    assert set(counts) == {"/" + t for t in sample_messages()}


def test_a_run_recording_decodes_without_vmnav(tmp_path):
    path = tmp_path / "run.mcap"
    toy_run("inproc", path, toy_config(sim_s=3.0))
    counts = _decode_generically(path)["counts"]
    assert counts["/sim/truth"] == 151 and counts["/clock"] == 31


def test_the_recorder_s_scene_carries_the_planned_path_for_a_generic_reader(tmp_path):
    """A real recorder with its Viz, fed a mission's planner messages: Foxglove's SceneUpdate,
    read back without vmnav, holds the planned path, the candidates and the structures."""
    samples = sample_messages()
    path = tmp_path / "scene.mcap"
    cfg = load_config(mission={"world": "tests/fixtures/pool.toml"})
    recorder = Recorder("recorder", RecordingWriter(path), viz_for(cfg, ("sim", "slam")))
    for k, topic in enumerate((topics.GOAL, topics.SLAM_GRAPH, topics.CANDIDATES, topics.PATH)):
        recorder.step(k * 100_000_000, [Envelope(topic, k * 100_000_000,
                                                 samples[topic].encode(), "planner", 0)])
    recorder.close()
    got = _decode_generically(path)
    planned = [list(p) for p in samples[topics.PATH].path]
    assert got["scene"]["path"] == [planned]
    assert got["scene"]["candidates"] == [[list(p) for p in samples[topics.CANDIDATES]
                                           .candidates[0].path]]
    assert len(got["scene"]["structures"]) == 1 + 5 + 1  # the pool: wall, 5 piles, buoy
    assert len(got["scene"]["ellipses"]) == 2  # one per keyframe of the graph
    assert set(got["scene"]) == {"structures", "goal", "ellipses", "candidates", "path"}


def test_a_drive_s_sonar_is_a_raw_image_for_a_generic_reader(tmp_path):
    path = tmp_path / "drive.mcap"
    cfg = load_config(run={"max_sim_time_s": 2.0}, mission={"world": "tests/fixtures/pool.toml",
                                                            "route": "explore"},
                      control={"pose_source": "sim/truth"})
    launch("drive", graph("drive"), cfg, "inproc", path)
    got = _decode_generically(path)
    assert got["sonar"] and all(s == [128, 150, "mono8", 128 * 150, 30.0] for s in got["sonar"])
    assert got["counts"]["/viz/truth"] == got["counts"]["/clock"]  # one pose per tick
    assert got["counts"]["/viz/tf"] == got["counts"]["/clock"]
