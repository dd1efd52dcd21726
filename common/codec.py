"""Frames <-> bytes: msgpack maps with numpy arrays as ``{dtype, shape, data}`` (DESIGN §3).

``encode(frame)`` writes ``{"schema": id, <fields>}``; ``decode(payload, expected, robot)`` checks
the schema id, every array's dtype/shape/byte length/finiteness and the robot, and raises one
:class:`FrameError` naming schema, field and reason. Decoded arrays view the payload (no copy).
"""
from __future__ import annotations

import struct
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from common.arrays import to_wire
from common.frames import SCHEMAS, Frame

F = TypeVar("F", bound=Frame)


class FrameError(ValueError):
    """A payload that is not a valid frame: which schema, which field, why."""

    def __init__(self, schema: str, field: str, reason: str):
        self.schema, self.field, self.reason = schema, field, reason
        super().__init__(f"{schema}.{field}: {reason}")


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return to_wire(value)
    if isinstance(value, BaseModel):
        return {k: _plain(getattr(value, k)) for k in type(value).model_fields}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


#: arrays of at least this many bytes are not copied into msgpack's buffer but joined in place
_BIG = 16 * 1024
_packer = msgpack.Packer(use_bin_type=True)  # autoreset: each pack* call returns the bytes of one item


def _bin_header(n: int) -> bytes:
    """msgpack bin 8/16/32 header (msgpack's Packer has no public call for it)."""
    return struct.pack(">BB", 0xC4, n) if n < 256 else (struct.pack(">BH", 0xC5, n) if n < 65536 else
                                                          struct.pack(">BI", 0xC6, n))


def _pack_parts(value: Any, parts: list) -> None:
    """Append the msgpack encoding of a plain value to ``parts``: maps item by item, big array
    buffers as (bin header, the buffer itself), everything else packed by msgpack, so
    :func:`encode` copies each big array once."""
    if isinstance(value, dict):
        parts.append(_packer.pack_map_header(len(value)))
        for k, v in value.items():
            parts.append(_packer.pack(k))
            _pack_parts(v, parts)
    elif isinstance(value, memoryview) and value.nbytes >= _BIG:
        parts.append(_bin_header(value.nbytes))
        parts.append(value.cast("B") if value.ndim != 1 or value.format != "B" else value)
    else:
        parts.append(_packer.pack(value))


def encode(frame: Frame) -> bytes:
    """Frame -> msgpack bytes (little-endian, C-order array bytes).

    Byte for byte what ``msgpack.packb(body, use_bin_type=True)`` gives, but array bytes are copied
    once (straight into the result) instead of into msgpack's buffer and again into the result.
    """
    body = {"schema": frame.schema_id}
    for k in type(frame).model_fields:
        body[k] = _plain(getattr(frame, k))
    parts: list = []
    _pack_parts(body, parts)
    return b"".join(parts)


def _field_of(err: dict) -> str:
    loc = [str(p) for p in err.get("loc", ())]
    return ".".join(loc) if loc else "<frame>"


def decode(payload: bytes | bytearray | memoryview, expected: type[F] | tuple[type[Frame], ...] | None = None,
           robot: str | None = None) -> F:
    """msgpack bytes -> validated frame.

    ``expected``: the model (or models) accepted; ``robot``: the robot name the frame must carry.
    Raises :class:`FrameError` for anything else.
    """
    want = expected if isinstance(expected, tuple) else ((expected,) if expected else ())
    want_name = "|".join(m.schema_id for m in want) if want else "frame"
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises a zoo of types for garbage
        raise FrameError(want_name, "<payload>", f"not msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(body, dict):
        raise FrameError(want_name, "<payload>", f"expected a msgpack map, got {type(body).__name__}")
    sid = body.pop("schema", None)
    if not isinstance(sid, str):
        raise FrameError(want_name, "schema", "missing schema id")
    model = SCHEMAS.get(sid)
    if model is None:
        raise FrameError(want_name, "schema", f"unknown schema id {sid!r}")
    if want and model not in want:
        raise FrameError(want_name, "schema", f"expected {want_name}, got {sid}")
    try:
        frame = model.model_validate(body)
    except ValidationError as e:
        first = e.errors(include_url=False)[0]
        more = f" (+{e.error_count() - 1} more)" if e.error_count() > 1 else ""
        raise FrameError(sid, _field_of(first), f"{first['msg']}{more}") from None
    except (TypeError, ValueError) as e:
        raise FrameError(sid, "<frame>", str(e)) from None
    if robot is not None and frame.robot != robot:
        raise FrameError(sid, "robot", f"frame is for robot {frame.robot!r}, this is {robot!r}")
    return frame
