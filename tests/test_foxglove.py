"""The live view: a real Foxglove WebSocket client watches a short run over Zenoh, decodes what it
receives with the schemas the server advertised (no vmnav code), and the run's payloads are the
same with and without the live server. Errors that must come before anything starts."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import struct
import subprocess
import threading
import time

import jsonschema
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from vmnav.shared.recording import payload_digest

from .conftest import VMNAV, run_cli

websockets = pytest.importorskip("websockets")

# foxglove-sdk 0.30 names the Foxglove WebSocket protocol (foxglove.websocket.v1) foxglove.sdk.v1
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
WANTED = {"/sensors/sonar": 3, "/sim/truth": 3, "/viz/tf": 3, "/viz/scene": 1,
          "/mission/goal": 1}  # topic: messages to decode (the goal and the scene: sent once)
# 40 s simulated: a subscription the SDK turns down is asked again after a second, and the run
# must still be going then
DRIVE = ["drive", "tests/fixtures/pool.toml", "--max-sim-time", "40", "--seed", "0"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _decoder(channel: dict):
    """A decoder built from the advertised schema alone."""
    if channel["encoding"] == "protobuf":
        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
        return cls.FromString
    schema = json.loads(channel["schema"])

    def decode(data: bytes):
        value = json.loads(data)
        jsonschema.validate(value, schema)
        return value
    return decode


async def _watch(port: int, run: subprocess.Popen) -> dict:
    """Connect, subscribe to WANTED, decode as many messages as it says; then stop reading (a
    client that has stalled) until the run ends."""
    deadline = time.monotonic() + 240
    ws = None
    while ws is None:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                          max_size=None)
        except (OSError, websockets.InvalidStatus):
            assert run.poll() is None and time.monotonic() < deadline, "no live server"
            await asyncio.sleep(0.1)
    subs, decoded, advertised, asked = {}, {}, {}, {}

    async def subscribe(ch: dict) -> None:
        sid = len(subs) + 1
        subs[sid] = {**ch, "decode": _decoder(ch)}
        asked[ch["topic"]] = time.monotonic()
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": ch["id"]}]}))

    while time.monotonic() < deadline and run.poll() is None:
        if all(len(decoded.get(t, [])) >= n for t, n in WANTED.items()):
            break
        # the SDK may turn down a subscription to a channel it has just advertised ("unknown
        # channel"): ask again for what has sent nothing a second after asking
        for topic, at in list(asked.items()):
            if topic not in decoded and time.monotonic() - at > 1.0:
                await subscribe(advertised[topic])
        try:
            frame = await asyncio.wait_for(ws.recv(), 1.0)
        except TimeoutError:
            continue
        except websockets.ConnectionClosed:
            break
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "advertise":
                for ch in msg["channels"]:
                    advertised[ch["topic"]] = ch
                    if ch["topic"] in WANTED and ch["id"] not in {c["id"] for c in subs.values()}:
                        await subscribe(ch)
        elif frame[0] == 0x01:  # message data: opcode, subscription id, timestamp, payload
            sid, stamp = struct.unpack_from("<IQ", frame, 1)
            ch = subs[sid]
            decoded.setdefault(ch["topic"], []).append((stamp, ch["decode"](frame[13:])))
    while run.poll() is None and time.monotonic() < deadline:  # stalled: read nothing more
        await asyncio.sleep(0.2)
    await ws.close()
    return {"decoded": decoded, "advertised": advertised}


@pytest.fixture(scope="module")
def watched_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    port = _free_port()
    path = tmp / "watched.mcap"
    run = subprocess.Popen([*VMNAV, *DRIVE, "--record", str(path), "--foxglove", str(port)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    result: dict = {}
    client = threading.Thread(target=lambda: result.update(asyncio.run(_watch(port, run))))
    client.start()
    out, err = run.communicate(timeout=300)
    client.join(30)
    assert run.returncode == 0, err
    return path, result, tmp


def test_a_foxglove_client_receives_and_decodes_the_live_run(watched_run):
    _path, got, _ = watched_run
    decoded, advertised = got["decoded"], got["advertised"]
    assert set(WANTED) <= set(decoded), decoded.keys()
    sonar_ch = advertised["/sensors/sonar"]
    assert sonar_ch["schemaName"] == "foxglove.RawImage"
    _, image = decoded["/sensors/sonar"][0]
    assert (image.encoding, image.width, image.height) == ("mono8", 128, 150)
    assert len(image.data) == 128 * 150
    truth = [m for _, m in decoded["/sim/truth"]]
    assert advertised["/sim/truth"]["schemaName"] == "vmnav.Truth"
    assert truth[-1].x_m > truth[0].x_m  # the vehicle moves along the pool's first leg
    tf = decoded["/viz/tf"][0][1].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
    entities = {e.id for _, m in decoded["/viz/scene"] for e in m.entities}
    assert "structures" in entities  # sent once at the start, sent again to a late client
    goal = decoded["/mission/goal"][0][1]  # sent once, before the client subscribed
    assert {"x_m", "y_m", "tolerance_m"} <= set(goal)


def test_a_watched_run_has_the_digest_of_an_unwatched_one(watched_run):
    path, _, tmp = watched_run
    plain = tmp / "plain.mcap"
    run_cli(*DRIVE, "--record", str(plain), timeout=300, check=True)
    assert payload_digest(path) == payload_digest(plain)


def _one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 1, proc.stderr
    # the paths a command will write are announced first; the failure is one line
    lines = [ln for ln in proc.stderr.strip().splitlines()
             if ln.strip() and not ln.startswith("will write ")]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def test_a_taken_port_fails_before_the_run_starts(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        t0 = time.monotonic()
        proc = run_cli(*DRIVE, "--record", str(tmp_path / "x.mcap"), "--foxglove", str(port))
        line = _one_line_error(proc)
    assert f"port {port}" in line and "taken" in line
    assert time.monotonic() - t0 < 30 and not (tmp_path / "x.mcap").exists()


def test_foxglove_needs_the_zenoh_runner(tmp_path):
    proc = run_cli(*DRIVE, "--runner", "inproc", "--record", str(tmp_path / "x.mcap"),
                   "--foxglove")
    assert "--runner zenoh" in _one_line_error(proc)


@pytest.mark.parametrize(("env", "expected"), [
    ({"VMNAV_ZENOH__ROUTER_ENDPOINT": "tcp/256.1.1.1:99999"}, "port '99999'"),
    ({"VMNAV_ZENOH__ROUTER_ENDPOINT": "tcp/256.1.1.1:7447"}, "not an IPv4 address"),
    ({"VMNAV_ZENOH__ROUTER_ENDPOINT": "tcpx/localhost:7447"}, "unknown protocol"),
])
def test_an_invalid_zenoh_endpoint_fails_at_once(tmp_path, env, expected):
    t0 = time.monotonic()
    proc = subprocess.run([*VMNAV, "demo", "--record", str(tmp_path / "d.mcap"),
                           "--max-sim-time", "2"], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=60)
    assert expected in _one_line_error(proc)
    assert time.monotonic() - t0 < 20  # not the minute the launcher would wait for services


@pytest.mark.parametrize(("text", "expected"), [
    ('{ connect: { endpoints: ["tcp/1.2.3.4:70000"] } }', "port '70000'"),
    ("{ connect: [", "is invalid"),
])
def test_an_invalid_zenoh_config_file_fails_at_once(tmp_path, text, expected):
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(text)
    proc = run_cli("demo", "--record", str(tmp_path / "d.mcap"), "--max-sim-time", "2",
                   "--zenoh-config", str(cfg), timeout=60)
    assert expected in _one_line_error(proc)


def test_the_layout_shows_only_topics_and_fields_vmnav_records():
    from pathlib import Path

    from vmnav.shared import topics

    layout = json.loads((Path(__file__).parents[1] / "deploy" / "foxglove-layout.json")
                        .read_text())
    panels = layout["configById"]
    shown = set(panels["3D!vmnav-map"]["topics"])
    shown.add(panels["Image!vmnav-sonar"]["imageMode"]["imageTopic"])
    recorded = {topics.channel(t) for t in topics.all_topics()}
    assert shown <= recorded, shown - recorded
    for path in panels["Plot!vmnav-uncertainty"]["paths"]:
        channel, field = path["value"].split(".", 1)
        assert channel in recorded
        assert field in topics.message_type(topics.topic_of_channel(channel)).model_fields
    assert set(layout["layout"]["second"].values()) >= {"Plot!vmnav-uncertainty",
                                                        "Image!vmnav-sonar"}


def test_a_replay_can_be_watched_live(watched_run):
    """`vmnav replay --foxglove`: the recording's own viz/* and sensors reach a client."""
    path, _, _ = watched_run
    port = _free_port()
    replay = subprocess.Popen([*VMNAV, "replay", str(path), "--speed", "4", "--foxglove",
                               str(port), "--connect", "tcp/127.0.0.1:9", "--wait", "20"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    result: dict = {}
    client = threading.Thread(target=lambda: result.update(asyncio.run(_watch(port, replay))))
    client.start()
    _, err = replay.communicate(timeout=300)
    client.join(30)
    assert replay.returncode == 0, err
    assert set(WANTED) <= set(result["decoded"])
    assert result["advertised"]["/viz/scene"]["schemaName"] == "foxglove.SceneUpdate"


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/router.example.com:7447", "udp/10.0.0.1:0",
    "tcp/localhost:7447#iface=lo", "unixsock-stream//tmp/zenoh.sock"])
def test_valid_zenoh_endpoints_pass(endpoint):
    from vmnav.shared.netcheck import check_endpoint

    check_endpoint(endpoint)


@pytest.mark.parametrize(("endpoint", "why"), [
    ("127.0.0.1:7447", "PROTOCOL/ADDRESS"), ("tcp/127.0.0.1", "HOST:PORT"),
    ("tcp/[::g]:7447", "IPv6"), ("tcp/host_name:7447", "host name"), ("tcp/1.2.3.4:-1", "port")])
def test_invalid_zenoh_endpoints_say_why(endpoint, why):
    from vmnav.shared.errors import ConfigError
    from vmnav.shared.netcheck import check_endpoint

    with pytest.raises(ConfigError, match=why):
        check_endpoint(endpoint)


def test_the_live_view_shows_the_whole_occupancy_grid_at_every_keyframe():
    # SLAM sends the whole grid every 20th keyframe and patches between: the live server
    # applies the patches and sends the whole grid on /slam/occupancy each time
    import numpy as np
    from foxglove_schemas_protobuf.Grid_pb2 import Grid

    from vmnav.shared import topics
    from vmnav.shared.bus import Envelope
    from vmnav.shared.live import LiveServer
    from vmnav.shared.messages import OccupancyGrid

    whole = OccupancyGrid(1, (0.0, 0.0), 0.2, np.full((3, 4), 10, np.int8))
    patch = OccupancyGrid(2, (0.6, 0.4), 0.2, np.array([[90, 80]], np.int8))  # row 2, cols 3-4
    server = LiveServer("127.0.0.1", _free_port(), None)
    try:
        server.publish([Envelope.wrap(topics.SLAM_OCCUPANCY, 1, whole)])
        server.publish([Envelope.wrap(topics.SLAM_OCCUPANCY_PATCH, 2, patch)])
        data, stamp = server._last[topics.SLAM_OCCUPANCY]
    finally:
        server.stop()
    shown = OccupancyGrid.from_proto(Grid.FromString(data))
    assert stamp == 2 and shown.origin_xy == (0.0, 0.0)
    expected = np.full((3, 5), -1, np.int8)
    expected[:, :4] = 10
    expected[2, 3:5] = (90, 80)
    np.testing.assert_array_equal(shown.occupancy, expected)
