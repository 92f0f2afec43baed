"""The recorder as a lockstep service: it consumes every data topic (`**`) and writes each tick's
inbox in (stamp, topic, publisher, seq) order, so the file of a run is itself deterministic. With
a `Viz`, it also writes the Foxglove-native `viz/*` topics derived from that inbox."""

from __future__ import annotations

from collections.abc import Sequence

from vmnav.shared.bus import Envelope
from vmnav.shared.recording import RecordingWriter
from vmnav.shared.viz import Viz


class Recorder:
    inputs = ("**",)
    outputs: tuple[str, ...] = ()

    def __init__(self, name: str, writer: RecordingWriter, viz: Viz | None = None) -> None:
        self.name = name
        self.writer = writer
        self.viz = viz

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            self.writer.write(env)
        if self.viz is not None:
            for env in self.viz.feed(inbox):
                self.writer.write(env)
        return []

    def close(self) -> None:
        self.writer.close()
