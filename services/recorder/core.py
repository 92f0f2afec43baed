"""The recorder as a lockstep service: it consumes every data topic (`**`) and writes each tick's
inbox in (stamp, topic, publisher, seq) order, so the file of a run is itself deterministic. With
a `Viz`, it also writes the Foxglove-native `viz/*` topics derived from that inbox. With
`sonar_every` = n it keeps every n-th sonar image (0: none), the largest part of a recording."""

from __future__ import annotations

from collections.abc import Sequence

from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.recording import RecordingWriter
from vmnav.shared.viz import Viz


class Recorder:
    inputs = ("**",)
    outputs: tuple[str, ...] = ()

    def __init__(self, name: str, writer: RecordingWriter, viz: Viz | None = None,
                 sonar_every: int = 1) -> None:
        self.name = name
        self.writer = writer
        self.viz = viz
        self.sonar_every = sonar_every
        self._sonar_seen = 0

    def _keep(self, env: Envelope) -> bool:
        if env.topic != topics.SONAR or self.sonar_every == 1:
            return True
        self._sonar_seen += 1
        return self.sonar_every > 0 and (self._sonar_seen - 1) % self.sonar_every == 0

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:
            if self._keep(env):
                self.writer.write(env)
        if self.viz is not None:
            for env in self.viz.feed(inbox):
                self.writer.write(env)
        return []

    def close(self) -> None:
        self.writer.close()
