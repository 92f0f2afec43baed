"""The recorder as a lockstep service: it consumes every data topic (`**`) and writes each tick's
inbox in (stamp, topic, publisher, seq) order, so the file of a run is itself deterministic."""

from __future__ import annotations

from collections.abc import Sequence

from vmnav.shared.bus import Envelope
from vmnav.shared.recording import RecordingWriter


class Recorder:
    inputs = ("**",)
    outputs: tuple[str, ...] = ()

    def __init__(self, name: str, writer: RecordingWriter) -> None:
        self.name = name
        self.writer = writer

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            self.writer.write(env)
        return []

    def close(self) -> None:
        self.writer.close()
