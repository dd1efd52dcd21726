"""Durable map: an append-only log of voxel deltas plus periodic snapshots, in one data directory.

Files in ``data_dir``:

- ``snapshot.bin`` — the whole map at some point: ``MAGIC``, u32 CRC32, u64 length, msgpack body
  ``{version, log_gen, voxel_size_m, class_names, arrays}``. Written to ``snapshot.tmp``, fsync'd,
  renamed over the old one, directory fsync'd: a crash leaves the old or the new snapshot, never half.
- ``log.<gen>`` — the records after that snapshot. Record = u32 payload length, u32 CRC32 of
  (type byte + payload), u8 type, payload (msgpack). Types: ``delta`` (one accepted cloud's
  :class:`VoxelDelta`) and ``evict`` (keys removed). The snapshot names the log generation that
  follows it, so a crash between the snapshot rename and the log switch never replays twice.

Durability (``fsync``): ``always`` — fsync after every record before it is acknowledged;
``interval`` — fsync at most every ``interval_s`` (records written but not yet fsync'd are not
acknowledged); ``never`` — flush to the OS only (survives a process kill, not a power cut).
On open, a torn or corrupt record (short header, short payload, CRC mismatch) ends the log: it is
logged, counted and cut off, and appends continue after the last good record.
"""
from __future__ import annotations

import logging
import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgpack
import numpy as np

from services.map_keeper.voxels import VoxelDelta

MAGIC = b"TTAMAP1\n"
HEADER = struct.Struct("<IIB")  # payload length, crc32(type + payload), type
T_DELTA, T_EVICT = 1, 2
SNAP_HEADER = struct.Struct("<IQ")  # crc32, body length
FsyncPolicy = Literal["always", "interval", "never"]


def _arr(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"d": a.dtype.str, "s": list(a.shape), "b": a.tobytes()}


def _unarr(m: dict) -> np.ndarray:
    return np.frombuffer(m["b"], dtype=np.dtype(m["d"])).reshape(m["s"]).copy()


def encode_delta(d: VoxelDelta) -> bytes:
    return msgpack.packb({"stamp_ns": d.stamp_ns, **{k: _arr(getattr(d, k)) for k in
                          ("keys", "count", "dmax", "dsum", "n_sem", "logit_obs", "class_sum")}}, use_bin_type=True)


def decode_delta(payload: bytes) -> VoxelDelta:
    m = msgpack.unpackb(payload, raw=False)
    return VoxelDelta(stamp_ns=int(m.pop("stamp_ns")), **{k: _unarr(v) for k, v in m.items()})


@dataclass
class Record:
    kind: int
    payload: bytes

    def delta(self) -> VoxelDelta:
        return decode_delta(self.payload)

    def evicted(self) -> np.ndarray:
        return np.frombuffer(self.payload, np.int64).copy()


@dataclass
class StoreCounters:
    appended: int = 0
    synced: int = 0  # records known durable (fsync'd, or flushed under 'never')
    fsyncs: int = 0
    torn: int = 0
    replayed: int = 0
    compactions: int = 0
    log_bytes: int = 0
    snapshot_bytes: int = 0


class MapStore:
    """The data directory of one map keeper (module docstring)."""

    def __init__(self, data_dir: str | os.PathLike, fsync: FsyncPolicy = "always", interval_s: float = 0.5,
                 log: logging.Logger | None = None):
        if fsync not in ("always", "interval", "never"):
            raise ValueError(f"fsync policy {fsync!r}: expected always, interval or never")
        self.dir = Path(data_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.policy, self.interval_s = fsync, float(interval_s)
        self.log = log or logging.getLogger("tta.map_keeper.store")
        self.counters = StoreCounters()
        self.gen = 0
        self._f = None
        self._last_sync = time.monotonic()
        self._pending = 0

    # paths ------------------------------------------------------------------------------------
    @property
    def snapshot_path(self) -> Path:
        return self.dir / "snapshot.bin"

    def log_path(self, gen: int) -> Path:
        return self.dir / f"log.{gen:08d}"

    def _fsync_dir(self) -> None:
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    # opening ----------------------------------------------------------------------------------
    def load_snapshot(self) -> dict | None:
        """The snapshot body (arrays decoded) or None; sets the log generation to follow."""
        p = self.snapshot_path
        if not p.exists():
            self.gen = 0
            return None
        raw = p.read_bytes()
        if not raw.startswith(MAGIC) or len(raw) < len(MAGIC) + SNAP_HEADER.size:
            raise ValueError(f"{p}: not a tta map snapshot")
        crc, n = SNAP_HEADER.unpack_from(raw, len(MAGIC))
        body = raw[len(MAGIC) + SNAP_HEADER.size:]
        if len(body) != n or zlib.crc32(body) != crc:
            raise ValueError(f"{p}: snapshot corrupt (crc/length mismatch)")
        m = msgpack.unpackb(body, raw=False)
        m["arrays"] = {k: _unarr(v) for k, v in m["arrays"].items()}
        self.gen = int(m["log_gen"])
        self.counters.snapshot_bytes = len(raw)
        return m

    def replay(self) -> Iterator[Record]:
        """Records of the current log generation, in order; a torn tail is logged and cut off.
        Older generations (already in the snapshot) are deleted."""
        for old in self.dir.glob("log.*"):
            try:
                g = int(old.suffix[1:])
            except ValueError:
                continue
            if g < self.gen:
                old.unlink()
        p = self.log_path(self.gen)
        if not p.exists():
            return
        data = p.read_bytes()
        off, good = 0, 0
        while off < len(data):
            reason = None
            if len(data) - off < HEADER.size:
                reason = "short_header"
            else:
                n, crc, kind = HEADER.unpack_from(data, off)
                end = off + HEADER.size + n
                if end > len(data):
                    reason = "short_payload"
                else:
                    payload = data[off + HEADER.size:end]
                    if zlib.crc32(bytes([kind]) + payload) != crc or kind not in (T_DELTA, T_EVICT):
                        reason = "crc_mismatch"
            if reason:
                self.counters.torn += 1
                self.log.warning("torn_record skipped file=%s offset=%d bytes=%d reason=%s records_ok=%d", p.name, off,
                                 len(data) - off, reason, good)
                with open(p, "r+b") as f:
                    f.truncate(off)
                    f.flush()
                    os.fsync(f.fileno())
                break
            good += 1
            self.counters.replayed += 1
            yield Record(kind, payload)
            off = end
        self.counters.log_bytes = off

    def open_for_append(self) -> None:
        self._f = open(self.log_path(self.gen), "ab")
        self.counters.log_bytes = self._f.tell()

    # appending --------------------------------------------------------------------------------
    def append(self, kind: int, payload: bytes) -> bool:
        """Write one record; returns True when it is durable under the policy (then acknowledge it)."""
        if self._f is None:
            self.open_for_append()
        hdr = HEADER.pack(len(payload), zlib.crc32(bytes([kind]) + payload), kind)
        self._f.write(hdr + payload)
        self.counters.appended += 1
        self.counters.log_bytes += len(hdr) + len(payload)
        self._pending += 1
        if self.policy == "always":
            self.sync()
        elif self.policy == "never":
            self._f.flush()
            self.counters.synced += self._pending
            self._pending = 0
        elif time.monotonic() - self._last_sync >= self.interval_s:
            self.sync()
        return self._pending == 0

    def append_delta(self, delta: VoxelDelta) -> bool:
        return self.append(T_DELTA, encode_delta(delta))

    def append_evict(self, keys: np.ndarray) -> bool:
        return self.append(T_EVICT, np.ascontiguousarray(keys, np.int64).tobytes())

    def sync(self) -> int:
        """Flush + fsync the log; returns how many records became durable."""
        if self._f is None or self._pending == 0:
            self._last_sync = time.monotonic()
            return 0
        self._f.flush()
        os.fsync(self._f.fileno())
        self.counters.fsyncs += 1
        n, self._pending = self._pending, 0
        self.counters.synced += n
        self._last_sync = time.monotonic()
        return n

    @property
    def pending(self) -> int:
        return self._pending

    # compaction -------------------------------------------------------------------------------
    def write_snapshot(self, arrays: dict[str, np.ndarray], voxel_size_m: float, class_names: list[str],
                       meta: dict | None = None) -> None:
        """Snapshot the map (everything the current log holds) and switch to a new, empty log."""
        self.sync()
        body = msgpack.packb({"version": 1, "log_gen": self.gen + 1, "voxel_size_m": float(voxel_size_m),
                              "class_names": list(class_names), "meta": dict(meta or {}),
                              "arrays": {k: _arr(v) for k, v in arrays.items()}}, use_bin_type=True)
        tmp = self.dir / "snapshot.tmp"
        with open(tmp, "wb") as f:
            f.write(MAGIC + SNAP_HEADER.pack(zlib.crc32(body), len(body)) + body)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.snapshot_path)
        self._fsync_dir()
        old = self.log_path(self.gen)
        if self._f is not None:
            self._f.close()
            self._f = None
        self.gen += 1
        self.open_for_append()
        self._fsync_dir()
        old.unlink(missing_ok=True)
        self.counters.compactions += 1
        self.counters.snapshot_bytes = len(MAGIC) + SNAP_HEADER.size + len(body)
        self.log.info("snapshot_written voxels=%d bytes=%d log_gen=%d", len(arrays.get("keys", ())),
                      self.counters.snapshot_bytes, self.gen)

    def close(self) -> None:
        if self._f is not None:
            self.sync()
            self._f.close()
            self._f = None
