"""Two runs at once on one machine do not hear each other, and nothing listens off loopback."""

from __future__ import annotations

import ipaddress
import json
import subprocess

import psutil

from vmnav.shared.recording import payload_digest

from .conftest import VMNAV, toy_config, toy_run


def test_two_concurrent_zenoh_runs_do_not_hear_each_other(tmp_path):
    procs = {
        seed: subprocess.Popen(
            [*VMNAV, "demo", "--runner", "zenoh", "--seed", str(seed), "--max-sim-time", "10",
             "--record", str(tmp_path / f"z{seed}.mcap"), "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for seed in (1, 2)
    }
    for seed, proc in procs.items():
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["seed"] == seed
    for seed in procs:
        alone = tmp_path / f"alone{seed}.mcap"
        toy_run("inproc", alone, toy_config(seed=seed, sim_s=10.0))
        assert payload_digest(tmp_path / f"z{seed}.mcap") == payload_digest(alone)


def _is_loopback(addr) -> bool:
    return ipaddress.ip_address(addr.ip.split("%")[0]).is_loopback


def test_nothing_listens_on_a_non_loopback_address(tmp_path):
    seen = []

    def on_tick(t_ns, status):
        if len(seen) == 0 and t_ns >= 1_000_000_000:
            procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
            for proc in procs:
                for conn in proc.net_connections(kind="inet"):
                    listening = conn.status == psutil.CONN_LISTEN
                    bound_udp = conn.type == 2 and conn.laddr  # SOCK_DGRAM
                    if listening or bound_udp:
                        seen.append((proc.pid, conn.laddr))

    toy_run("zenoh", tmp_path / "r.mcap", toy_config(sim_s=3.0), on_tick=on_tick)
    assert len(seen) >= 4  # the launcher's router and every service peer listen
    offenders = [(pid, a) for pid, a in seen if not _is_loopback(a)]
    assert offenders == []
