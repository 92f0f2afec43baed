"""Every channel of a recording decodes with a generic reader: mcap and its protobuf decoder,
Python's json, and the channel's own JSON Schema. The decoding runs in a fresh interpreter that
never imports vmnav."""

from __future__ import annotations

import json
import subprocess
import sys

from vmnav.shared.bus import Envelope
from vmnav.shared.recording import RecordingWriter

from .conftest import toy_config, toy_run
from .test_messages import sample_messages

GENERIC_READER = r'''
import json, sys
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


counts = {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), JsonDecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        if channel.message_encoding == "protobuf":
            assert decoded.DESCRIPTOR.full_name == schema.name  # all-zero fields: 0 bytes
        else:
            assert isinstance(decoded, dict) and decoded
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
assert not any(m == "vmnav" or m.startswith("vmnav.") for m in sys.modules), "vmnav imported"
print(json.dumps(counts))
'''


def _decode_generically(path) -> dict[str, int]:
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
    counts = _decode_generically(path)
    assert set(counts) == {"/" + t for t in sample_messages()}


def test_a_run_recording_decodes_without_vmnav(tmp_path):
    path = tmp_path / "run.mcap"
    toy_run("inproc", path, toy_config(sim_s=3.0))
    counts = _decode_generically(path)
    assert counts["/sim/truth"] == 151 and counts["/clock"] == 31
