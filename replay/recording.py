"""MCAP recordings (DESIGN §4): one channel per key expression, message encoding ``msgpack``,
schema name = frame schema id, log time = frame stamp (ns), chunked and zstd-compressed.

``RecordingWriter`` writes frames (or already-encoded payloads) to a file; ``read_recording``
yields ``RecordedMessage`` in log-time order. Frames are stored byte for byte as they travel.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from common.codec import decode, encode
from common.frames import SCHEMAS, Frame

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "tta-pydantic"  # schema data: JSON {field: annotation} of the pydantic model


def _schema_data(schema_id: str) -> bytes:
    model = SCHEMAS.get(schema_id)
    if model is None:
        return b"{}"
    return json.dumps({k: str(v.annotation) for k, v in model.model_fields.items()}).encode()


@dataclass(frozen=True)
class RecordedMessage:
    key: str
    schema_id: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    def frame(self, expected=None) -> Frame:
        return decode(self.data, expected)


class RecordingWriter:
    """Write frames to an MCAP file: ``with RecordingWriter(path) as w: w.write(key, frame)``."""

    def __init__(self, path: str | os.PathLike, compression: str = "zstd", chunk_size: int = 4 << 20,
                 metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp)
        self._w.start(profile="tta", library="tta")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.count = 0
        if metadata:
            self._w.add_metadata("tta", dict(metadata))

    def _channel(self, key: str, schema_id: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            sid = self._schemas.get(schema_id)
            if sid is None:
                sid = self._w.register_schema(schema_id, SCHEMA_ENCODING, _schema_data(schema_id))
                self._schemas[schema_id] = sid
            ch = self._w.register_channel(key, MESSAGE_ENCODING, sid)
            self._channels[key] = ch
        return ch

    def write(self, key: str, frame: Frame, publish_time_ns: int | None = None) -> None:
        self.write_encoded(key, frame.schema_id, frame.stamp_ns, encode(frame), publish_time_ns)

    def write_encoded(self, key: str, schema_id: str, log_time_ns: int, data: bytes,
                      publish_time_ns: int | None = None) -> None:
        ch = self._channel(key, schema_id)
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        self._w.add_message(ch, log_time=int(log_time_ns), data=bytes(data),
                            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns), sequence=seq)
        self.count += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if self._f.closed:
            return
        self._w.finish()
        self._f.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_recording(path: str | os.PathLike, keys: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """Messages of ``path`` in log-time order (optionally only the given keys)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=list(keys) if keys is not None else None):
            yield RecordedMessage(channel.topic, schema.name if schema else "", message.log_time, message.publish_time,
                                  bytes(message.data))


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
