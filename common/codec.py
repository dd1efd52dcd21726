"""Frames <-> bytes: msgpack maps with numpy arrays as ``{dtype, shape, data}`` (DESIGN §3).

``encode(frame)`` writes ``{"schema": id, <fields>}``; ``decode(payload, expected, robot)`` checks
the schema id, every array's dtype/shape/byte length/finiteness and the robot, and raises one
:class:`FrameError` naming schema, field and reason. Decoded arrays view the payload (no copy).
"""
from __future__ import annotations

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


def encode(frame: Frame) -> bytes:
    """Frame -> msgpack bytes (little-endian, C-order array bytes)."""
    body = {"schema": frame.schema_id}
    for k in type(frame).model_fields:
        body[k] = _plain(getattr(frame, k))
    return msgpack.packb(body, use_bin_type=True)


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
