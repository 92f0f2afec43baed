"""A recording replayed over Zenoh reaches a separate subscriber process complete and in order."""

from __future__ import annotations

import subprocess
import time

from vmnav.shared.recording import iter_envelopes
from vmnav.shared.zenoh_runner import free_port

from .conftest import VMNAV, run_cli, toy_config, toy_run


def test_replay_is_received_complete_and_in_order_by_another_process(tmp_path):
    original = tmp_path / "original.mcap"
    toy_run("inproc", original, toy_config(sim_s=5.0))
    received = tmp_path / "received.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    subscriber = subprocess.Popen(
        [*VMNAV, "record", "--namespace", "replay-test", "--out", str(received),
         "--listen", endpoint, "--idle-timeout", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)  # the subscriber's router must listen before the replay connects
        rep = run_cli("replay", str(original), "--fast", "--namespace", "replay-test",
                      "--connect", endpoint, timeout=120)
        assert rep.returncode == 0, rep.stderr
        _, err = subscriber.communicate(timeout=60)
    finally:
        subscriber.kill()
    assert subscriber.returncode == 0, err
    sent = [(e.topic, e.stamp_ns, e.publisher, e.seq, e.payload) for e in iter_envelopes(original)]
    got = [(e.topic, e.stamp_ns, e.publisher, e.seq, e.payload) for e in iter_envelopes(received)]
    assert len(got) == len(sent) > 500
    assert got == sorted(sent, key=lambda r: (r[1], r[0], r[2], r[3]))  # stamp order, then topic


def test_paced_replay_takes_simulated_time_over_speed(tmp_path):
    original = tmp_path / "original.mcap"
    toy_run("inproc", original, toy_config(sim_s=2.0))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    subscriber = subprocess.Popen(
        [*VMNAV, "record", "--namespace", "paced", "--out", str(tmp_path / "r.mcap"),
         "--listen", endpoint, "--idle-timeout", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)
        t0 = time.monotonic()
        rep = run_cli("replay", str(original), "--speed", "2", "--namespace", "paced",
                      "--connect", endpoint)
        elapsed = time.monotonic() - t0
        subscriber.communicate(timeout=60)
    finally:
        subscriber.kill()
    assert rep.returncode == 0, rep.stderr
    assert elapsed >= 1.0  # 2 s of simulated time at 2x cannot take less than 1 s
