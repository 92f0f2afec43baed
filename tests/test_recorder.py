"""The recorder: a killed recorder leaves a readable file; a terminated one finishes it; a service
that dies stops the run with a message that names it instead of hanging."""

from __future__ import annotations

import json
import os
import signal
import time

import psutil
import pytest
from mcap.stream_reader import StreamReader

from vmnav.shared.errors import RecordingError, RunError
from vmnav.shared.messages import Truth
from vmnav.shared.recording import inspect, iter_envelopes
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

from .conftest import toy_config


def _service_process(name: str) -> psutil.Process:
    for child in psutil.Process().children(recursive=True):
        if f"service {name} " in " ".join(child.cmdline()) + " ":
            return child
    raise AssertionError(f"no process for service {name}")


def _run_and_signal(tmp_path, victim: str, sig: int, at_tick: int = 150,
                    min_bytes: int = 16384):
    """A long Zenoh toy run with small chunks; `victim` gets `sig` at the first tick from
    `at_tick` on at which the recording holds `min_bytes` (about 300 messages in closed chunks):
    the recorder receives over Zenoh at its own pace, and on a loaded machine it had written 33
    messages by tick 150."""
    cfg = toy_config(sim_s=600.0, target_xy_m=(1e6, 0.0)).with_overrides(
        recorder={"chunk_size_bytes": 4096}, run={"stall_timeout_s": 30.0})
    path = tmp_path / "run.mcap"
    ticks = []

    sent = []

    def on_tick(t_ns, status):
        ticks.append(t_ns)
        if (not sent and len(ticks) >= at_tick and path.exists()
                and path.stat().st_size >= min_bytes):
            sent.append(len(ticks))
            os.kill(_service_process(victim).pid, sig)

    t0 = time.monotonic()
    with pytest.raises(RunError) as err:
        launch("toy", graph("toy"), cfg, "zenoh", path, on_tick)
    return path, str(err.value), len(ticks), time.monotonic() - t0


def _stream_records(path):
    records, error = [], None
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                records.append(rec)
        except Exception as exc:  # the truncated tail
            error = exc
    return records, error


def test_sigkilled_recorder_leaves_a_file_readable_up_to_its_last_chunk(tmp_path):
    path, message, ticks, _ = _run_and_signal(tmp_path, "recorder", signal.SIGKILL)
    assert "service recorder died" in message
    records, _error = _stream_records(path)
    messages = [r for r in records if type(r).__name__ == "Message"]
    assert len(messages) > 100  # the chunks closed before the kill
    assert not any(type(r).__name__ == "Footer" for r in records)
    with pytest.raises(RecordingError, match="truncated"):
        inspect(path)
    truths = [e for e in iter_envelopes(path, allow_truncated=True) if e.topic == "sim/truth"]
    assert truths and all(isinstance(e.decode(), Truth) for e in truths)
    stamps = [e.stamp_ns for e in truths]
    assert stamps == sorted(stamps)


def test_recover_makes_a_killed_recording_whole_for_an_indexed_reader(tmp_path, cli):
    from mcap.reader import make_reader

    path, _message, _ticks, _ = _run_and_signal(tmp_path, "recorder", signal.SIGKILL)
    records, _error = _stream_records(path)
    streamed = [r for r in records if type(r).__name__ == "Message"]
    with open(path, "rb") as f:  # an indexed reader finds no summary in the killed file
        try:
            killed_summary = make_reader(f).get_summary()
        except Exception:  # mcap raises on the garbage where the footer should be
            killed_summary = None
    assert killed_summary is None
    out = tmp_path / "recovered.mcap"
    proc = cli("recover", str(path), "--out", str(out), "--json", check=True)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["messages"] == len(streamed) and not report["complete"]
    assert f"kept {len(streamed)} messages" in " ".join(proc.stderr.split())
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes  # finished and indexed
        assert summary.statistics.message_count == len(streamed)
        indexed = [(m.channel_id, m.log_time, m.sequence, m.data)
                   for _, _, m in reader.iter_messages(log_time_order=False)]
    assert len(indexed) == len(streamed)
    assert sorted((m.log_time, m.sequence, m.data) for m in streamed) == sorted(
        (t, q, d) for _, t, q, d in indexed)
    info = inspect(out)  # vmnav reads it as a finished recording, metadata and all
    assert not info.truncated and info.metadata["vmnav.run"]["graph"] == "toy"
    assert [e.payload for e in iter_envelopes(out)] == [
        e.payload for e in iter_envelopes(path, allow_truncated=True)]


def test_recover_of_a_non_mcap_file_is_a_one_line_error(tmp_path, cli):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap")
    proc = cli("recover", str(bad))
    assert proc.returncode == 1 and proc.stderr.startswith("error:")
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_sigterm_makes_the_recorder_finish_its_file(tmp_path):
    path, message, ticks, _ = _run_and_signal(tmp_path, "recorder", signal.SIGTERM)
    assert "service recorder" in message
    info = inspect(path)  # complete: footer and summary written
    assert not info.truncated
    assert info.messages > 100


def test_a_dead_controller_stops_the_run_and_the_recording_is_finished(tmp_path):
    path, message, ticks, wall_s = _run_and_signal(tmp_path, "toy-controller", signal.SIGKILL)
    assert "service toy-controller died" in message
    assert "exited with code -9" in message
    assert ticks < 400  # noticed within a few ticks, not at the 600 s limit
    info = inspect(path)
    assert not info.truncated and info.messages > 100


# Bytes per simulated second of a drive on the pool: format 1 (JSON, the sonar as base64) wrote
# 76 KB/s, format 2 writes 62 KB/s, most of it the sonar's speckle and background noise, which
# compress no further (3.7 bits per pixel). The limit leaves room for new topics, not for JSON.
DRIVE_BYTES_PER_SIM_S = 72_000


def test_a_drive_s_recording_stays_under_its_bytes_per_simulated_second(tmp_path):
    from mcap.reader import make_reader

    from vmnav.shared.config import load_config

    path = tmp_path / "drive.mcap"
    cfg = load_config(run={"max_sim_time_s": 20.0}, mission={"world": "tests/fixtures/pool.toml",
                                                             "route": "explore"},
                      control={"pose_source": "sim/truth"})
    result = launch("drive", graph("drive"), cfg, "inproc", path)
    per_s = path.stat().st_size / (result.end_ns / 1e9)
    assert per_s < DRIVE_BYTES_PER_SIM_S, f"{per_s:.0f} bytes per simulated second"
    sonar = cfg.sim.sonar
    with open(path, "rb") as f:
        stored = [m.data for _, c, m in make_reader(f).iter_messages(topics=["/sensors/sonar"])]
    assert len(stored) == 101
    assert max(map(len, stored)) <= sonar.n_bins * sonar.n_beams + 64  # raw bytes, no base64


@pytest.mark.parametrize(("every", "kept"), [(1, 7), (3, 3), (0, 0)])
def test_the_recorder_keeps_every_nth_sonar_image_when_asked(tmp_path, every, kept):
    from vmnav.services.recorder.core import Recorder
    from vmnav.shared.bus import Envelope
    from vmnav.shared.recording import RecordingWriter

    from .test_messages import sample_messages

    sonar, truth = (sample_messages()[t].encode() for t in ("sensors/sonar", "sim/truth"))
    recorder = Recorder("recorder", RecordingWriter(tmp_path / "r.mcap"), sonar_every=every)
    for i in range(7):
        recorder.step(i * 200_000_000, [Envelope("sensors/sonar", i * 200_000_000, sonar, "sim", i),
                                        Envelope("sim/truth", i * 200_000_000, truth, "sim", i)])
    recorder.close()
    envs = list(iter_envelopes(tmp_path / "r.mcap"))
    images = [e.seq for e in envs if e.topic == "sensors/sonar"]
    assert images == list(range(0, 7, every or 7))[:kept]
    assert sum(e.topic == "sim/truth" for e in envs) == 7  # nothing else is thinned


def _raw_mcap(path, metadata, channels):
    """An MCAP written without vmnav's writer: `channels` is [(topic, schema name, schema
    encoding, message encoding, payloads)]."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        for name, data in metadata.items():
            w.add_metadata(name, data)
        for topic, schema, sch_enc, msg_enc, payloads in channels:
            sid = w.register_schema(schema, sch_enc, b"{}")
            cid = w.register_channel("/" + topic, msg_enc, sid, {"publisher": "sim"})
            for i, p in enumerate(payloads):
                w.add_message(cid, i * 20_000_000, p, i * 20_000_000, i)
        w.finish()


def test_a_format_1_recording_reads_as_the_same_bus_payloads(tmp_path):
    """Format 1 stored truth and the sonar as JSON (the image base64): they read back as the
    protobuf payloads the bus carries now, and digest like a format 2 file of the same run."""
    import base64

    from vmnav.shared.bus import Envelope
    from vmnav.shared.recording import RecordingWriter, payload_digest

    from .test_messages import sample_messages

    truth, sonar = sample_messages()["sim/truth"], sample_messages()["sensors/sonar"]
    old_truth = json.dumps({"x_m": 1.0, "y_m": -2.0, "yaw_rad": 0.3, "u_mps": 1.2, "v_mps": 0.1,
                            "r_radps": 0.01, "collided": False}).encode()
    old_sonar = json.dumps({"range_min_m": 0.5, "range_max_m": 30.0, "n_bins": 3, "n_beams": 2,
                            "bearings_rad": [-1.1, 1.1],
                            "image": base64.b64encode(sonar.image).decode()}).encode()
    old = tmp_path / "format1.mcap"
    _raw_mcap(old, {"vmnav.run": {"seed": "0"}}, [
        ("sim/truth", "vmnav.Truth", "jsonschema", "json", [old_truth] * 3),
        ("sensors/sonar", "vmnav.SonarImage", "jsonschema", "json", [old_sonar] * 2)])
    got = {(e.topic, e.seq): e.payload for e in iter_envelopes(old)}
    assert got[("sim/truth", 2)] == truth.encode() and got[("sensors/sonar", 1)] == sonar.encode()
    new = tmp_path / "format2.mcap"
    writer = RecordingWriter(new)
    for (topic, seq), payload in sorted(got.items()):
        writer.write(Envelope(topic, seq * 20_000_000, payload, "sim", seq))
    writer.close()
    assert payload_digest(old) == payload_digest(new)


def test_a_recording_of_a_newer_format_is_refused_with_its_version(tmp_path):
    path = tmp_path / "future.mcap"
    _raw_mcap(path, {"vmnav.format": {"version": "9"}}, [])
    with pytest.raises(RecordingError, match="recording format 9 is newer"):
        inspect(path)
    with pytest.raises(RecordingError, match="format 9"):
        list(iter_envelopes(path))
