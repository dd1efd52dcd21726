"""Record live Zenoh traffic to an MCAP recording: :class:`Recorder` (used by ``tta record``).

Lossless up to a bound: a direct Zenoh callback only appends ``(key, bytes, receive time)`` to a
bounded queue (``depth`` samples and ``max_queue_bytes``); a writer thread validates each payload
with :func:`common.codec.decode` and writes the original bytes with schema name = the payload's
``schema`` field and log time = the frame's ``stamp_ns`` (publish time = receive wall clock, ns).
A full queue drops the sample and counts it; an undecodable payload is counted, logged once per
key, and skipped. :meth:`Recorder.stop` drains the queue and finishes a valid, indexed file.
"""
from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import zenoh

from common.bus import undeclare_all
from common.codec import FrameError, decode
from common.recording import RecordingWriter, parse_key_expr

log = logging.getLogger("tta.record")


@dataclass
class RecordStats:
    """Messages written per key, samples dropped (queue full) and rejected (undecodable)."""

    path: str
    written: dict[str, int] = field(default_factory=dict)
    received: int = 0
    dropped: int = 0
    rejected: int = 0
    rejected_by_key: dict[str, int] = field(default_factory=dict)
    bytes_written: int = 0
    duration_s: float = 0.0
    queue_max: int = 0

    @property
    def total(self) -> int:
        return sum(self.written.values())

    def summary_lines(self) -> list[str]:
        lines = [f"recorded path={self.path} messages={self.total} received={self.received} dropped={self.dropped} "
                 f"rejected={self.rejected} bytes={self.bytes_written} duration_s={self.duration_s:.3f}"]
        lines += [f"  written key={k} messages={n}" for k, n in sorted(self.written.items())]
        lines += [f"  rejected key={k} payloads={n}" for k, n in sorted(self.rejected_by_key.items())]
        return lines


class Recorder:
    """``rec = Recorder(session, "out.mcap", ["tta/r1/**"]); rec.start(); ...; stats = rec.stop()``.

    ``depth``: samples the queue holds before dropping; ``max_queue_bytes``: the same bound in bytes;
    ``max_messages``: stop by itself after writing that many (``done`` is set).
    ``overflow``: ``"drop"`` (count and drop when full) or ``"block"`` (hold the Zenoh callback until
    there is room: back-pressure reaches publishers that use ``CongestionControl.BLOCK``, e.g.
    ``tta replay --rate max``; DROP publishers then lose samples in the transport instead).
    ``status_key``: answer queries there with the counters as JSON (``tta record`` uses
    ``tta/<robot>/status/record``): a query is answered only after the samples sent before it on
    the same link, so a replay's closing barrier (:func:`common.bus.barrier`) waits for the
    recorder too instead of closing its session on frames still in its transmit queue.
    """

    def __init__(self, session: zenoh.Session, path: str | os.PathLike, keys: Iterable[str] = ("tta/r1/**",),
                 depth: int = 1024, max_queue_bytes: int = 512 << 20, max_messages: int | None = None,
                 compression: str = "zstd", chunk_size: int = 1 << 20, metadata: dict[str, str] | None = None,
                 overflow: str = "drop", status_key: str | None = None):
        if overflow not in ("drop", "block"):
            raise ValueError(f"overflow {overflow!r}: expected 'drop' or 'block'")
        self.overflow = overflow
        self.session = session
        self.keys = list(keys)
        for k in self.keys:
            parse_key_expr(k)  # ValueError on an invalid key expression
        self.depth, self.max_queue_bytes, self.max_messages = depth, max_queue_bytes, max_messages
        self.writer = RecordingWriter(path, compression=compression, chunk_size=chunk_size,
                                      metadata={"keys": " ".join(self.keys), **(metadata or {})})
        self.stats = RecordStats(str(path))
        self.done = threading.Event()
        self._q: collections.deque = collections.deque()
        self._q_bytes = 0
        self._cond = threading.Condition()
        self._stopping = False
        self._subs: list = []
        self.status_key = status_key
        self._thread = threading.Thread(target=self._drain, name="recorder-writer", daemon=True)
        self._t0 = 0.0

    def start(self) -> Recorder:
        self._t0 = time.monotonic()
        self._thread.start()
        for k in self.keys:
            self._subs.append(self.session.declare_subscriber(k, zenoh.handlers.Callback(self._on_sample, indirect=False)))
        if self.status_key is not None:
            self._subs.append(self.session.declare_queryable(
                self.status_key, zenoh.handlers.Callback(self._on_query, indirect=False)))
        log.info("recording path=%s keys=%s depth=%d", self.stats.path, ",".join(self.keys), self.depth)
        return self

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            with self._cond:
                self.stats.received += 1
                if self._stopping:
                    return
                while self.overflow == "block" and self._full(len(item[1])) and not self._stopping:
                    self._cond.wait(0.1)
                if self._full(len(item[1])) or self._stopping:
                    self.stats.dropped += 1
                    if self.stats.dropped == 1 or self.stats.dropped % 100 == 0:
                        log.warning("dropped key=%s reason=queue_full depth=%d total=%d", item[0], self.depth,
                                    self.stats.dropped)
                    return
                self._q.append(item)
                self._q_bytes += len(item[1])
                self.stats.queue_max = max(self.stats.queue_max, len(self._q))
                self._cond.notify_all()
        except Exception as e:  # never raise into Zenoh
            log.error("callback_failed error=%r", e)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            with self._cond:
                body = {"service": "record", "path": self.stats.path, "written": self.stats.total,
                        "received": self.stats.received, "dropped": self.stats.dropped,
                        "rejected": self.stats.rejected, "queued": len(self._q)}
            query.reply(self.status_key, json.dumps(body))
        except Exception as e:  # never raise into Zenoh
            log.error("status_reply_failed error=%r", e)

    def _full(self, nbytes: int) -> bool:
        return len(self._q) >= self.depth or (bool(self._q) and self._q_bytes + nbytes > self.max_queue_bytes)

    def _drain(self) -> None:
        while True:
            with self._cond:
                while not self._q and not self._stopping:
                    self._cond.wait(0.2)
                if not self._q and self._stopping:
                    return
                key, data, recv_ns = self._q.popleft()
                self._q_bytes -= len(data)
                self._cond.notify_all()
            self._write(key, data, recv_ns)

    def _write(self, key: str, data: bytes, recv_ns: int) -> None:
        if self.max_messages is not None and self.stats.total >= self.max_messages:
            return
        try:
            frame = decode(data)
        except FrameError as e:
            self.stats.rejected += 1
            n = self.stats.rejected_by_key.get(key, 0) + 1
            self.stats.rejected_by_key[key] = n
            if n == 1 or n % 100 == 0:
                log.warning("rejected key=%s schema=%s field=%s reason=%s total=%d", key, e.schema, e.field, e.reason, n)
            return
        try:
            self.writer.write_encoded(key, frame.schema_id, frame.stamp_ns, data, publish_time_ns=recv_ns)
        except Exception as e:
            log.error("write_failed key=%s error=%r", key, e)
            self.done.set()
            return
        self.stats.written[key] = self.stats.written.get(key, 0) + 1
        self.stats.bytes_written += len(data)
        if self.max_messages is not None and self.stats.total >= self.max_messages:
            self.done.set()

    def stop(self) -> RecordStats:
        """Stop subscribing, write what is queued, finish the file (summary, index); idempotent."""
        undeclare_all(self._subs)
        self._subs.clear()
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join()
        self.writer.close()
        self.stats.duration_s = time.monotonic() - self._t0
        log.info("recorded path=%s messages=%d dropped=%d rejected=%d", self.stats.path, self.stats.total,
                 self.stats.dropped, self.stats.rejected)
        return self.stats
