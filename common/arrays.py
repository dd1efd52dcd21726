"""numpy array fields for frames: the wire form and the checks.

On the wire an array is a msgpack map ``{dtype, shape, data}`` with ``dtype`` a numpy
type string in little-endian byte order (``"<f4"``), ``shape`` a list of ints and ``data``
the raw C-order bytes. Decoding is zero-copy (``np.frombuffer``; the array is read-only).

A field is declared with :func:`array` giving the dtype, the shape (ints are fixed sizes,
strings are named dimensions that must agree across the fields of one frame, ``None``
is free), whether every value must be finite, and whether it holds rigid transforms (the one check of
every frame's ``T_a_b``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic_core import PydanticCustomError, core_schema

#: Keys of the wire map of one array; a map with exactly these keys is an array.
WIRE_KEYS = frozenset(("dtype", "shape", "data"))

Dim = int | str | None


def _shape_text(shape: tuple[Dim, ...]) -> str:
    return "(" + ", ".join("?" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


@dataclass(frozen=True)
class ArraySpec:
    """What one array field must be: dtype, shape pattern, finiteness."""

    dtype: str
    shape: tuple[Dim, ...]
    finite: bool = False
    #: alternative last dimensions, e.g. paths with (x, y) or (x, y, yaw)
    last_dims: tuple[int, ...] = ()
    #: (..., 4, 4) rigid transforms: last row 0 0 0 1, a rotation block (orthonormal, det +1)
    rigid: bool = False

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype).newbyteorder("<") if np.dtype(self.dtype).itemsize > 1 else np.dtype(self.dtype)

    def describe(self) -> str:
        return f"{np.dtype(self.dtype).name} {_shape_text(self.shape)}"

    def _fail(self, got: str) -> PydanticCustomError:
        return PydanticCustomError("array", "expected {expected}, got {got}", {"expected": self.describe(), "got": got})

    def validate(self, value: Any) -> np.ndarray:
        if isinstance(value, dict) and WIRE_KEYS.issubset(value.keys()):
            arr = from_wire(value, self)
        elif isinstance(value, np.ndarray):
            arr = value
        else:
            raise self._fail(type(value).__name__)
        want = self.np_dtype
        if arr.dtype.kind != want.kind or arr.dtype.itemsize != want.itemsize:
            raise self._fail(f"{arr.dtype.name} {_shape_text(arr.shape)}")
        if len(self.shape) != arr.ndim:
            raise self._fail(f"{arr.dtype.name} {_shape_text(arr.shape)}")
        for i, (d, n) in enumerate(zip(self.shape, arr.shape, strict=True)):
            if isinstance(d, int) and d != n:
                raise self._fail(f"{arr.dtype.name} {_shape_text(arr.shape)}")
            if i == arr.ndim - 1 and self.last_dims and n not in self.last_dims:
                raise self._fail(f"{arr.dtype.name} {_shape_text(arr.shape)}")
        if self.finite and arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise PydanticCustomError("finite", "{bad} non-finite values (NaN/inf) where only finite values mean something", {"bad": bad})
        if self.rigid:
            check_rigid(arr)
        return arr

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate, serialization=core_schema.plain_serializer_function_ser_schema(lambda a: a)
        )


def array(dtype: str, shape: tuple[Dim, ...], finite: bool = False, last_dims: tuple[int, ...] = (),
          rigid: bool = False) -> Any:
    """Annotation for an ndarray field: ``points: array("float32", ("N", 3), finite=True)``."""
    return Annotated[np.ndarray, ArraySpec(dtype, tuple(shape), finite, tuple(last_dims), rigid)]


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def check_rigid(T: np.ndarray) -> None:
    """Raise (a pydantic error) unless every (4, 4) of ``T`` (..., 4, 4) is a rigid transform: last
    row 0 0 0 1, rotation block orthonormal (``R Rᵀ`` within 1e-4 of I) with determinant > 0.

    The tolerances are ``np.isclose``'s test written out (|a − b| ≤ atol + rtol·|b|; NaN fails) and
    the determinant by the rule of Sarrus: a 4×4 is checked in ~50 µs instead of ~175 µs, and every
    frame with a transform passes here once per decode."""
    T = np.asarray(T, np.float64).reshape(-1, 4, 4)
    bad_row = ~np.all(np.abs(T[:, 3] - _LAST_ROW) <= 1e-9 + 1e-5 * _LAST_ROW, axis=1)
    if bad_row.any():
        raise PydanticCustomError("transform", "transform {i}: last row must be 0 0 0 1",
                                  {"i": int(np.flatnonzero(bad_row)[0])})
    R = T[:, :3, :3]
    ortho = np.all(np.abs(R @ R.transpose(0, 2, 1) - _EYE3) <= 1e-4 + 1e-5 * _EYE3, axis=(1, 2))
    a, b, c = R[:, 0], R[:, 1], R[:, 2]
    det = (a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1]) - a[:, 1] * (b[:, 0] * c[:, 2] - b[:, 2] * c[:, 0])
           + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0]))
    bad_rot = ~ortho | ~(det >= 0)
    if bad_rot.any():
        raise PydanticCustomError("transform", "transform {i}: rotation block is not a rotation",
                                  {"i": int(np.flatnonzero(bad_rot)[0])})


def to_wire(arr: np.ndarray) -> dict:
    """ndarray -> ``{dtype, shape, data}`` (little-endian, C order)."""
    if arr.dtype.byteorder == ">" or (arr.dtype.byteorder == "=" and np.little_endian is False):
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    arr = np.ascontiguousarray(arr)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.data if arr.size else b""}


def from_wire(value: dict, spec: ArraySpec | None = None) -> np.ndarray:
    """``{dtype, shape, data}`` -> read-only ndarray viewing ``data`` (no copy)."""
    def fail(got: str) -> PydanticCustomError:
        what = spec.describe() if spec else "an array"
        return PydanticCustomError("array", "expected {expected}, got {got}", {"expected": what, "got": got})

    dtype_s, shape, data = value.get("dtype"), value.get("shape"), value.get("data")
    if not isinstance(dtype_s, str) or not isinstance(shape, list | tuple) or not isinstance(data, bytes | bytearray | memoryview):
        raise fail("a malformed array map")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise fail(f"shape {shape!r}")
    try:
        dt = np.dtype(dtype_s)
    except Exception:  # numpy parses dtype strings: TypeError, ValueError, even SyntaxError for ","
        raise fail(f"dtype {dtype_s!r}") from None
    if dt.kind not in "biuf" or dt.byteorder == ">":
        raise fail(f"dtype {dtype_s!r}")
    n = math.prod(shape)
    if n * dt.itemsize != len(data):
        raise fail(f"{len(data)} data bytes for shape {tuple(shape)} of {dt.name} ({n * dt.itemsize} needed)")
    return np.frombuffer(data, dtype=dt).reshape(shape)
