"""The live view: a Foxglove WebSocket server (foxglove-sdk) fed by a run's Zenoh namespace.

It runs as its own process (`python -m vmnav.shared.live`), a plain subscriber of
`vmnav/<run_id>/**`: it takes no part in the lockstep, so a run with and without it publishes the
same payloads. Its Zenoh callback only appends to a bounded queue (the oldest sample is dropped
when it is full) and the SDK drops the oldest messages of a client that cannot keep up, so
neither a slow client nor the server itself can hold a publisher back.

Channels are named and typed as in a recording (`/sensors/sonar` as foxglove.RawImage with its
geometry in the channel metadata, vmnav's own schemas, and the Foxglove-native `viz/*` views of
`shared/viz.py`), so `deploy/foxglove-layout.json` shows a recording and a live run alike.
"""

from __future__ import annotations

import argparse
import collections
import json
import signal
import sys
import threading
from typing import Any

from vmnav.shared import occupancy_feed, topics
from vmnav.shared.bus import Envelope, decode_batch
from vmnav.shared.errors import RunError, VmnavError
from vmnav.shared.netcheck import DEFAULT_HOST, FOXGLOVE_PORT

QUEUE_SAMPLES = 4096  # Zenoh samples waiting for the server thread; the oldest go first


class _Subscriptions:
    """The SDK's listener: remembers which topics a client just subscribed to."""

    def __init__(self) -> None:
        self.topics: collections.deque[str] = collections.deque()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.topics.append(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass


class LiveServer:
    """Envelopes in, Foxglove channels out: one channel per topic, created on first use.

    A client that subscribes late still gets what is sent once or rarely (the goal, the virtual
    map, the structures): on each subscription the topic's last message is sent again, and for
    `/viz/scene` every entity it has shown so far. The occupancy map goes out whole on
    `/slam/occupancy` at every keyframe: the patches SLAM publishes between its whole grids
    (shared/occupancy_feed.py) are applied here, so the live map is never behind."""

    def __init__(self, host: str, port: int, viz: Any | None) -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.subscriptions = _Subscriptions()
        self.server = foxglove.start_server(name="vmnav", host=host, port=port,
                                            context=self.context,
                                            server_listener=self.subscriptions)
        self.viz = viz
        self._channels: dict[str, Any] = {}
        self._last: dict[str, tuple[bytes, int]] = {}
        self._scene: dict[str, Any] = {}  # entity id -> the SceneEntity last sent
        self._occupancy: Any = None  # the whole grid, the patches applied

    def _channel(self, topic: str, extra: dict[str, str]) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            schema = topics.message_type(topic).record_schema()
            ch = self._fg.Channel(
                topics.channel(topic), message_encoding=schema.message_encoding,
                schema=self._fg.Schema(name=schema.name, encoding=schema.encoding,
                                       data=schema.data),
                metadata=extra, context=self.context)
            self._channels[topic] = ch
        return ch

    def publish(self, envs: list[Envelope]) -> None:
        derived = self.viz.feed(envs) if self.viz is not None else []
        for env in envs:
            if env.topic in occupancy_feed.TOPICS:
                self._occupancy = occupancy_feed.follow(self._occupancy, env)
                if env.topic == topics.SLAM_OCCUPANCY_PATCH and self._occupancy is not None:
                    derived.append(Envelope.wrap(topics.SLAM_OCCUPANCY, env.stamp_ns,
                                                 self._occupancy))
        for env in [*envs, *derived]:
            try:
                cls = topics.message_type(env.topic)
            except VmnavError:
                continue  # not a vmnav topic: nothing to describe it with
            data, extra = cls.to_record(env.payload, env.stamp_ns)
            self._channel(env.topic, extra).log(data, log_time=env.stamp_ns)
            self._last[env.topic] = (data, env.stamp_ns)
            if env.topic == topics.VIZ_SCENE:
                for entity in env.decode().proto.entities:
                    self._scene[entity.id] = entity

    def resend(self) -> None:
        """Send again what late subscribers would otherwise never see."""
        while self.subscriptions.topics:
            topic = topics.topic_of_channel(self.subscriptions.topics.popleft())
            if topic not in self._last:
                continue
            data, stamp_ns = self._last[topic]
            if topic == topics.VIZ_SCENE:
                from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

                data = SceneUpdate(entities=list(self._scene.values())).SerializeToString()
            self._channels[topic].log(data, log_time=stamp_ns)

    def stop(self) -> None:
        self.server.stop()


def serve_namespace(namespace: str, connect: list[str], config_file: str | None, host: str,
                    port: int, viz: Any | None) -> None:
    """Serve `namespace` until SIGTERM / SIGINT. Prints one JSON line once it listens."""
    from vmnav.shared.zenoh_runner import open_session, session_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        live = LiveServer(host, port, viz)
    except Exception as exc:  # the SDK raises its own error when the port is taken
        raise RunError(f"the live Foxglove server cannot listen on {host}:{port}: {exc}"
                       ) from None
    samples: collections.deque[Any] = collections.deque(maxlen=QUEUE_SAMPLES)
    ready = threading.Event()

    def on_sample(sample: Any) -> None:  # Zenoh's thread: append and return at once
        samples.append(sample)
        ready.set()

    session = open_session(session_config("peer", ["tcp/127.0.0.1:0"], connect, config_file))
    prefix = len(topics.key(namespace, ""))
    sub = session.declare_subscriber(topics.key(namespace, "**"), on_sample)
    print(json.dumps({"listening": f"ws://{host}:{live.server.port}", "namespace": namespace}),
          flush=True)
    try:
        while not stop.is_set():
            live.resend()
            if not ready.wait(0.2):
                continue
            ready.clear()
            while samples:
                s = samples.popleft()
                att = s.attachment.to_bytes() if s.attachment is not None else b""
                live.publish(decode_batch(str(s.key_expr)[prefix:], s.payload.to_bytes(), att))
    finally:
        sub.undeclare()
        session.close()
        live.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vmnav.shared.live", description=__doc__)
    p.add_argument("--namespace", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--zenoh-config")
    p.add_argument("--host", default=DEFAULT_HOST)
    p.add_argument("--port", type=int, default=FOXGLOVE_PORT)
    p.add_argument("--world", default="", help="the world whose structures the scene shows")
    p.add_argument("--tick-ns", type=int, default=100_000_000)
    p.add_argument("--graph-period-ns", type=int, default=10_000_000_000)
    p.add_argument("--tf-from-truth", action="store_true")
    p.add_argument("--no-viz", action="store_true", help="the stream carries viz/* already")
    a = p.parse_args(argv)
    try:
        viz = None
        if not a.no_viz:
            from vmnav.shared.viz import Viz
            from vmnav.shared.world import load_world

            viz = Viz(load_world(a.world) if a.world else None, a.tick_ns, a.graph_period_ns,
                      a.tf_from_truth)
        serve_namespace(a.namespace, a.connect, a.zenoh_config, a.host, a.port, viz)
    except VmnavError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
