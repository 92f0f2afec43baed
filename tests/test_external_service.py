"""docs/DESIGN.md's wire protocol is enough to write a service: a toy-controller that speaks it
with raw Zenoh (tests/external_toy_controller.py) takes the built-in one's place in a run of
real processes, and the run's payloads are those of the built-in run."""

from __future__ import annotations

import sys
from pathlib import Path

from vmnav.shared.recording import inspect, payload_digest

from .conftest import VMNAV, attached_demo, toy_config, toy_run

EXTERNAL = Path(__file__).parent / "external_toy_controller.py"


def test_a_service_written_from_the_protocol_alone_joins_a_run(tmp_path):
    record = attached_demo(tmp_path, "ext", [
        *([*VMNAV, "service", name, "--namespace", "ext", "--connect", "{endpoint}"]
          for name in ("toy-plant", "recorder")),
        [sys.executable, str(EXTERNAL), "ext", "{endpoint}"]])
    counts = {c.topic: c.count for c in inspect(record).channels
              if c.publisher == "toy-controller"}
    assert counts["control/thrust"] >= 40 and counts["mission/status"] == 51
    alone = tmp_path / "alone.mcap"
    toy_run("inproc", alone, toy_config(sim_s=5.0))
    assert payload_digest(record) == payload_digest(alone)
