"""docs/DESIGN.md's wire protocol is enough to write a service: a toy-controller that speaks it
with raw Zenoh (tests/external_toy_controller.py) takes the built-in one's place in a run of
real processes, and the run's payloads are those of the built-in run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from vmnav.shared.recording import inspect, payload_digest
from vmnav.shared.zenoh_runner import free_port

from .conftest import VMNAV, run_cli, toy_config, toy_run

EXTERNAL = Path(__file__).parent / "external_toy_controller.py"


def test_a_service_written_from_the_protocol_alone_joins_a_run(tmp_path):
    port = free_port()
    router = tmp_path / "router.json5"
    router.write_text(f'{{ mode: "router", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},'
                      ' scouting: { multicast: { enabled: false } } }')
    endpoint = f"tcp/127.0.0.1:{port}"
    record = tmp_path / "external.mcap"
    procs = [subprocess.Popen([*VMNAV, "service", name, "--namespace", "ext", "--connect",
                               endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
             for name in ("toy-plant", "recorder")]
    procs.append(subprocess.Popen([sys.executable, str(EXTERNAL), "ext", endpoint],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    try:
        proc = run_cli("demo", "--attach", "--run-id", "ext", "--zenoh-config", str(router),
                       "--max-sim-time", "5", "--record", str(record))
        assert proc.returncode == 0, proc.stderr
        for p in procs:
            p.wait(timeout=60)
            assert p.returncode == 0, p.stderr.read()
    finally:
        for p in procs:
            p.kill()
    counts = {c.topic: c.count for c in inspect(record).channels
              if c.publisher == "toy-controller"}
    assert counts["control/thrust"] >= 40 and counts["mission/status"] == 51
    alone = tmp_path / "alone.mcap"
    toy_run("inproc", alone, toy_config(sim_s=5.0))
    assert payload_digest(record) == payload_digest(alone)
