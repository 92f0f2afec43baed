"""MCAP recordings: writing a run, reading it back, checking it, and digesting its payloads.

Channels are `/<topic>` with the topic's schema (so a generic reader decodes every message), one
channel per (topic, publisher); the channel's metadata names the publisher and each message's MCAP
`sequence` is the publisher's sequence number. log_time = publish_time = the simulated stamp.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from vmnav.shared import __version__, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.errors import RecordingError, UnknownTopicError
from vmnav.shared.messages import ProtoMessage

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "vmnav"
FORMAT_KEY = "vmnav.format"
FORMAT_VERSION = 2
"""Recording format. 1: every sensor message JSON (no `vmnav.format` record). 2: truth, DVL, IMU
as vmnav protobuf, the sonar as foxglove.RawImage with its geometry in the channel metadata, the
`viz/*` topics. Format 1 files are read by converting their JSON payloads."""
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


class RecordingWriter:
    """Writes envelopes to a chunked, compressed MCAP file.

    The file is opened unbuffered, so every chunk the writer closes is on disk at once: a recorder
    killed with SIGKILL leaves a file that reads up to its last closed chunk.
    """

    def __init__(
        self,
        path: Path,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_size_bytes: int = 1 << 20,
        compression: str = "zstd",
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = _DirectSink(self.path)
        self._writer = Writer(
            self._file, chunk_size=chunk_size_bytes, compression=_COMPRESSION[compression]
        )
        self._writer.start(profile=PROFILE, library=f"vmnav/{__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, str], int] = {}
        self.count = 0
        self._writer.add_metadata(FORMAT_KEY, {"version": str(FORMAT_VERSION)})
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, data)
        self._closed = False

    def _channel(self, topic: str, publisher: str, extra: dict[str, str]) -> int:
        """One channel per (topic, publisher, what the stored form needs in the metadata)."""
        ckey = (topic, publisher, json.dumps(extra, sort_keys=True))
        cid = self._channels.get(ckey)
        if cid is None:
            schema = topics.message_type(topic).record_schema()
            sid = self._schemas.get(schema.name)
            if sid is None:
                sid = self._writer.register_schema(schema.name, schema.encoding, schema.data)
                self._schemas[schema.name] = sid
            cid = self._writer.register_channel(
                topics.channel(topic), schema.message_encoding, sid,
                {"publisher": publisher, **extra},
            )
            self._channels[ckey] = cid
        return cid

    def write(self, env: Envelope) -> None:
        data, extra = topics.message_type(env.topic).to_record(env.payload, env.stamp_ns)
        cid = self._channel(env.topic, env.publisher, extra)
        self._writer.add_message(cid, env.stamp_ns, data, env.stamp_ns, max(env.seq, 0))
        self.count += 1

    def close(self) -> None:
        """Write the summary and footer. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()


class _DirectSink:
    """A write-through file for the MCAP writer. The writer wraps raw files in a BufferedWriter,
    which would hold the last chunk in memory; this sink hands every write to the OS at once."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        os.close(self._fd)


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass
class ChannelInfo:
    topic: str
    publisher: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self.first_ns is None or self.last_ns == self.first_ns:
            return 0.0
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


@dataclass
class RecordingInfo:
    path: Path
    truncated: bool
    messages: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    channels: list[ChannelInfo] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def to_json(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "truncated": self.truncated,
            "messages": self.messages,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "channels": [
                {
                    "topic": c.topic,
                    "publisher": c.publisher,
                    "schema": c.schema_name,
                    "schema_encoding": c.schema_encoding,
                    "message_encoding": c.message_encoding,
                    "count": c.count,
                    "rate_hz": round(c.rate_hz, 3),
                }
                for c in self.channels
            ],
            "metadata": self.metadata,
        }


def check_readable(path: Path) -> None:
    """A RecordingError unless `path` is a file that starts as an MCAP file does."""
    _check_file(path)


def _check_file(path: Path) -> None:
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")


def _records(path: Path) -> Iterator[Any]:
    """Every record of the file in order; a truncated tail ends the iteration with a `_Truncated`
    sentinel instead of an exception."""
    with open(path, "rb") as f:
        try:
            yield from StreamReader(f, validate_crcs=True).records
        except (McapError, EOFError, ValueError, OSError) as exc:
            yield _Truncated(str(exc) or type(exc).__name__)


@dataclass
class _Truncated:
    why: str


def scan(path: Path, allow_truncated: bool = False) -> Iterator[tuple[Channel, Message]]:
    """(channel, message) pairs in file order. A file cut short raises `RecordingError` at its
    end unless `allow_truncated`, in which case the readable part is returned."""
    _check_file(path)
    channels: dict[int, Channel] = {}
    complete = False
    for rec in _records(path):
        if isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            yield channels[rec.channel_id], rec
        elif isinstance(rec, Metadata) and rec.name == FORMAT_KEY:
            _check_format(path, rec.metadata)
        elif isinstance(rec, Footer):
            complete = True
        elif isinstance(rec, _Truncated):
            break
    if not complete and not allow_truncated:
        raise RecordingError(
            f"{path}: truncated MCAP (no footer): the recorder did not finish it; "
            "its readable part is kept, use --allow-truncated to read it"
        )


def _check_format(path: Path, metadata: dict[str, str]) -> None:
    version = metadata.get("version", "?")
    if not version.isdigit() or int(version) > FORMAT_VERSION:
        raise RecordingError(
            f"{path}: recording format {version} is newer than this vmnav reads "
            f"(format {FORMAT_VERSION} and older): use the vmnav that wrote it"
        )


def bus_payload(topic: str, channel: Channel, data: bytes) -> bytes:
    """The payload as it travelled on the bus, of a message stored on `channel` (either format:
    format 1 stored sensors as JSON, format 2 stores some messages in a Foxglove schema)."""
    try:
        cls = topics.message_type(topic)
    except UnknownTopicError:
        return data  # not a vmnav topic: kept as it is
    if channel.message_encoding == "json" and issubclass(cls, ProtoMessage):
        return cls.from_legacy_json(data)
    return cls.from_record(data, channel.metadata)


def iter_envelopes(path: Path, allow_truncated: bool = False) -> Iterator[Envelope]:
    """Every message of a recording as the envelope the bus carried, in file order."""
    for ch, msg in scan(path, allow_truncated):
        topic = topics.topic_of_channel(ch.topic)
        yield Envelope(
            topic,
            msg.log_time,
            bus_payload(topic, ch, bytes(msg.data)),
            ch.metadata.get("publisher", ""),
            msg.sequence,
        )


def inspect(path: Path, allow_truncated: bool = False) -> RecordingInfo:
    """Topics, schemas, counts, rates, simulated duration and metadata of a recording."""
    _check_file(path)
    info = RecordingInfo(Path(path), truncated=True)
    schemas: dict[int, Schema] = {}
    chans: dict[int, ChannelInfo] = {}
    for rec in _records(path):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel) and rec.id not in chans:
            sch = schemas.get(rec.schema_id)
            chans[rec.id] = ChannelInfo(
                topics.topic_of_channel(rec.topic),
                rec.metadata.get("publisher", ""),
                sch.name if sch else "",
                sch.encoding if sch else "",
                rec.message_encoding,
            )
        elif isinstance(rec, Message):
            c = chans[rec.channel_id]
            c.count += 1
            c.first_ns = rec.log_time if c.first_ns is None else min(c.first_ns, rec.log_time)
            c.last_ns = rec.log_time if c.last_ns is None else max(c.last_ns, rec.log_time)
            info.messages += 1
            info.start_ns = rec.log_time if info.start_ns is None else min(info.start_ns,
                                                                         rec.log_time)
            info.end_ns = rec.log_time if info.end_ns is None else max(info.end_ns, rec.log_time)
        elif isinstance(rec, Metadata):
            if rec.name == FORMAT_KEY:
                _check_format(path, rec.metadata)
            info.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, DataEnd | Footer):
            info.truncated = False
        elif isinstance(rec, _Truncated):
            break
    if info.truncated and not allow_truncated:
        raise RecordingError(
            f"{path}: truncated MCAP (no footer): {info.messages} messages readable; "
            "the recorder did not finish it (use --allow-truncated to inspect the readable part)"
        )
    info.channels = sorted(chans.values(), key=lambda c: (c.topic, c.publisher))
    return info


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """Every metadata record of the file: through the summary's index when the file has one
    (a finished recording: a few seeks), else by reading the whole file."""
    _check_file(path)
    try:
        with open(path, "rb") as f:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is not None and summary.metadata_indexes:
                return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (McapError, EOFError, ValueError, OSError, struct.error):
        pass  # cut short or damaged: the records themselves say what they can
    return {r.name: dict(r.metadata) for r in _records(path) if isinstance(r, Metadata)}


def payload_digest(path: Path, include_timing: bool = False) -> str:
    """SHA-256 over (topic, stamp, publisher, seq, payload) of every message, in stamp order.

    Timing topics carry wall-clock figures and are excluded unless asked for (docs/DESIGN.md).
    """
    envs = [e for e in iter_envelopes(path) if include_timing or not topics.is_timing(e.topic)]
    envs.sort(key=Envelope.order_key)
    h = hashlib.sha256()
    for e in envs:
        head = json.dumps([e.topic, e.stamp_ns, e.publisher, e.seq]).encode()
        h.update(len(head).to_bytes(4, "little") + head)
        h.update(len(e.payload).to_bytes(8, "little") + e.payload)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Recovering a recording whose writer died


@dataclass
class Recovered:
    out: Path
    messages: int  # messages kept
    complete: bool  # the input had its footer: nothing was lost
    end_ns: int | None  # the stamp of the last message kept
    bytes_read: int  # the size of the input
    why: str = ""  # where the input broke off

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "messages": self.messages, "complete": self.complete,
                "end_s": None if self.end_ns is None else self.end_ns / 1e9,
                "input_bytes": self.bytes_read, "truncated_at": self.why}


def recover(path: Path, out: Path) -> Recovered:
    """Rewrite `path`, cut short by a writer that died, into a finished and indexed MCAP at `out`:
    every schema, channel, metadata record, attachment and message up to the last complete
    record (a chunk cut off in the middle is dropped whole). Payloads are copied unchanged."""
    _check_file(path)
    if Path(out).resolve() == Path(path).resolve():
        raise RecordingError(f"{out}: the recovered file must not overwrite its input")
    size = Path(path).stat().st_size
    with open(out, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=f"vmnav/{__version__} (recovered)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        kept, last, complete, why = 0, None, False, ""
        for rec in _records(path):
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                    dict(rec.metadata))
            elif isinstance(rec, Message):
                writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                   rec.publish_time, rec.sequence)
                kept += 1
                last = rec.log_time if last is None else max(last, rec.log_time)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                writer.add_attachment(rec.log_time, rec.create_time, rec.name, rec.media_type,
                                      rec.data)
            elif isinstance(rec, Footer):
                complete = True
            elif isinstance(rec, _Truncated):
                why = rec.why
                break
        writer.finish()
    return Recovered(Path(out), kept, complete, last, size, why)
