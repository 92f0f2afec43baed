"""The recorder: a killed recorder leaves a readable file; a terminated one finishes it; a service
that dies stops the run with a message that names it instead of hanging."""

from __future__ import annotations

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


def _run_and_signal(tmp_path, victim: str, sig: int, at_tick: int = 150):
    """A long Zenoh toy run with small chunks; `victim` gets `sig` at tick `at_tick`."""
    cfg = toy_config(sim_s=600.0, target_xy_m=(1e6, 0.0)).with_overrides(
        recorder={"chunk_size_bytes": 4096}, run={"stall_timeout_s": 30.0})
    path = tmp_path / "run.mcap"
    ticks = []

    def on_tick(t_ns, status):
        ticks.append(t_ns)
        if len(ticks) == at_tick:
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
