"""msgpack with numpy arrays, encoded the way openpi's client encodes them.

An array travels as a msgpack map with binary keys:

    {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": "<f4", b"shape": [C, A]}

and a numpy scalar as `{b"__npgeneric__": True, b"data": <python value>, b"dtype": "<i8"}`.
`dtype` is numpy's `dtype.str` (byte order + kind + item size). Object, void and
complex arrays are refused both ways: nothing on the wire can build a Python object.
Decoding checks that the byte count matches dtype and shape, so a truncated or forged
frame is a `WireError`, never a silently wrong array.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

_ARRAY = b"__ndarray__"
_SCALAR = b"__npgeneric__"
_REFUSED_KINDS = frozenset("OVc")  # objects, structured/void, complex (as openpi)
_MAX_NDIM = 8


class WireError(ValueError):
    """A frame that is not valid msgpack-numpy, or holds what we refuse to decode."""


def _encode_numpy(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic) and value.dtype.kind in _REFUSED_KINDS:
        raise WireError(f"cannot send a numpy array of dtype {value.dtype}")
    if isinstance(value, np.ndarray):
        contiguous = np.ascontiguousarray(value)
        return {
            _ARRAY: True,
            b"data": contiguous.tobytes(),
            b"dtype": contiguous.dtype.str,
            b"shape": list(contiguous.shape),
        }
    if isinstance(value, np.generic):
        return {_SCALAR: True, b"data": value.item(), b"dtype": value.dtype.str}
    raise WireError(f"cannot send a value of type {type(value).__name__}")


def _decoded_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str):
        raise WireError("array dtype must be a string such as '<f4'")
    try:
        dtype = np.dtype(raw)
    except TypeError as error:
        raise WireError(f"unknown array dtype {raw!r}") from error
    if dtype.kind in _REFUSED_KINDS or dtype.fields is not None:
        raise WireError(f"refused array dtype {raw!r}")
    return dtype


def _decoded_array(entry: dict[Any, Any]) -> np.ndarray:
    dtype = _decoded_dtype(entry.get(b"dtype", entry.get("dtype")))
    shape = entry.get(b"shape", entry.get("shape"))
    data = entry.get(b"data", entry.get("data"))
    if not isinstance(shape, list | tuple) or len(shape) > _MAX_NDIM:
        raise WireError("array shape must be a list of at most 8 sizes")
    if not all(isinstance(size, int) and size >= 0 for size in shape):
        raise WireError(f"array shape {shape!r} must hold non-negative integers")
    if not isinstance(data, bytes):
        raise WireError("array data must be raw bytes")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(
            f"array of shape {list(shape)} and dtype {dtype.str} needs {expected} bytes, got {len(data)}"
        )
    # A private, writable copy: the frame's buffer is not kept alive by the array.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _decode_numpy(entry: dict[Any, Any]) -> Any:
    if _ARRAY in entry or "__ndarray__" in entry:
        return _decoded_array(entry)
    if _SCALAR in entry or "__npgeneric__" in entry:
        dtype = _decoded_dtype(entry.get(b"dtype", entry.get("dtype")))
        value = entry.get(b"data", entry.get("data"))
        if not isinstance(value, bool | int | float):
            raise WireError("numpy scalar data must be a number")
        return dtype.type(value)
    return entry


def pack(message: Any) -> bytes:
    """Encode a message (dicts, lists, numbers, strings, bytes, numpy arrays) as one frame."""
    try:
        return msgpack.packb(message, default=_encode_numpy, use_bin_type=True)
    except (TypeError, OverflowError) as error:
        raise WireError(f"cannot encode message: {error}") from error


def unpack(frame: bytes) -> Any:
    """Decode one frame; any malformation is a `WireError`."""
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise WireError("expected a binary frame")
    try:
        return msgpack.unpackb(frame, object_hook=_decode_numpy, raw=False, strict_map_key=False)
    except WireError:
        raise
    except (
        msgpack.ExtraData,
        msgpack.FormatError,
        msgpack.StackError,
        ValueError,
        TypeError,
    ) as error:
        raise WireError(f"not a msgpack frame: {str(error) or type(error).__name__}") from error
    except Exception as error:  # msgpack raises a few undocumented types on garbage
        raise WireError(f"not a msgpack frame: {type(error).__name__}: {error}") from error


def unpack_map(frame: bytes) -> dict[str, Any]:
    """Decode a frame that must be a map with string keys (every request and reply)."""
    message = unpack(frame)
    if not isinstance(message, dict):
        raise WireError(f"expected a map, got {type(message).__name__}")
    if not all(isinstance(key, str) for key in message):
        raise WireError("map keys must be strings")
    return message
