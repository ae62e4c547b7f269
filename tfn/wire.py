"""The policy server's message format: msgpack maps, numpy arrays as dtype + shape + bytes.

Never pickle: a message is data only. An array travels as the map
`{"__ndarray__": 1, "dtype": "<f4", "shape": [N, 3], "data": <raw bytes, C order>}`; dtypes are
limited to `ARRAY_DTYPES` (little-endian numbers and bools), so decoding can only ever build
plain numpy arrays. Every decoding error is a `WireError` that says what is wrong and where in
the message ("act.points: ..."), so a server can answer it and keep serving.
"""
from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY_DTYPES = ("<f4", "<f8", "<i4", "<i8", "|u1", "|b1")
"""The dtypes an array may have on the wire (float32/64, int32/64, uint8, bool; little-endian)."""
MAX_MESSAGE_BYTES = 64 << 20
"""The largest message either side accepts by default (64 MiB: a few million points)."""
_ARRAY_KEY = "__ndarray__"


class WireError(ValueError):
    """A message that cannot be decoded or does not have the expected fields (says which)."""


def _encode_default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        if arr.dtype.str not in ARRAY_DTYPES:
            raise WireError(f"arrays of dtype {arr.dtype} cannot be sent; use one of {list(ARRAY_DTYPES)}")
        return {_ARRAY_KEY: 1, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise WireError(f"cannot send a {type(obj).__name__}: only maps, lists, numbers, strings, bytes and arrays")


def encode(message: dict) -> bytes:
    """A dict of builtins and numpy arrays -> msgpack bytes."""
    return msgpack.packb(message, default=_encode_default, use_bin_type=True)


def _decode_array(m: dict, where: str) -> np.ndarray:
    dtype, shape, data = m.get("dtype"), m.get("shape"), m.get("data")
    if dtype not in ARRAY_DTYPES:
        raise WireError(f"{where}: array dtype {dtype!r} is not one of {list(ARRAY_DTYPES)}")
    if not (isinstance(shape, list) and all(type(s) is int and s >= 0 for s in shape) and len(shape) <= 8):
        raise WireError(f"{where}: array shape {shape!r} is not a list of at most 8 sizes")
    if not isinstance(data, bytes):
        raise WireError(f"{where}: array data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * np.dtype(dtype).itemsize        # Python ints: no overflow
    if len(data) != expected:
        raise WireError(f"{where}: array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _revive(obj: Any, where: str):
    if isinstance(obj, dict):
        if _ARRAY_KEY in obj:
            return _decode_array(obj, where)
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise WireError(f"{where}: map keys must be strings, got {k!r}")
            out[k] = _revive(v, f"{where}.{k}" if where else k)
        return out
    if isinstance(obj, list):
        return [_revive(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    return obj


def decode(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """msgpack bytes -> a dict with numpy arrays revived; WireError for anything else."""
    if len(data) > max_bytes:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:        # untrusted bytes: whatever the parser raises is the sender's fault
        raise WireError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise WireError(f"a message must be a map, got {type(obj).__name__}")
    try:
        return _revive(obj, "")
    except RecursionError:
        raise WireError("a message nested too deeply") from None


def array_field(message: dict, key: str, where: str, dtype_kind: str, shape: tuple, finite: bool = True,
                optional: bool = False) -> np.ndarray | None:
    """message[key] checked: an array whose dtype kind is in `dtype_kind` ("f", "iu", "b"...), whose
    shape matches `shape` (None: any size on that axis), and (floats) finite."""
    if key not in message:
        if optional:
            return None
        raise WireError(f"{where}: missing field '{key}' (has {sorted(message)})")
    value = message[key]
    if not isinstance(value, np.ndarray):
        raise WireError(f"{where}.{key}: expected an array, got {type(value).__name__}")
    if value.dtype.kind not in dtype_kind:
        raise WireError(f"{where}.{key}: dtype {value.dtype} is not of kind {dtype_kind!r}")
    if value.ndim != len(shape) or any(want is not None and got != want for got, want in zip(value.shape, shape)):
        pretty = tuple("N" if s is None else s for s in shape)
        raise WireError(f"{where}.{key}: shape {value.shape} does not match {pretty}")
    if finite and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise WireError(f"{where}.{key}: contains NaN or infinite values")
    return value
