"""Binds the recorder core to a run: where to write, with which metadata and chunking."""

from __future__ import annotations

from vmnav.services.recorder.core import Recorder
from vmnav.shared.errors import ConfigError
from vmnav.shared.recording import RecordingWriter
from vmnav.shared.viz import Viz, viz_for
from vmnav.shared.wiring import RunContext


def make(name: str, ctx: RunContext) -> Recorder:
    if ctx.recording is None:
        raise ConfigError("the recorder needs a recording path (--record FILE)")
    cfg = ctx.config.recorder
    writer = RecordingWriter(ctx.recording, ctx.metadata, cfg.chunk_size_bytes, cfg.compression)
    simulated = "sim" in ctx.services  # a vehicle in a world (not the toy graph's bus demo)
    viz: Viz | None = viz_for(ctx.config, ctx.services) if cfg.viz and simulated else None
    return Recorder(name, writer, viz, cfg.sonar_every)
