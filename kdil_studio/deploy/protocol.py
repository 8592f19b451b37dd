"""The policy server's wire format: msgpack messages over WebSocket, numpy arrays inline, no pickle.

Every message is one binary WebSocket frame holding a msgpack map with ``"v"`` (the
protocol version, :data:`VERSION`) and ``"type"``. A numpy array is the map
``{"__nd__": 1, "dtype": "<uint8|uint16|int16|int32|int64|float32|float64|bool>", "shape":
[...], "data": <bytes, C order, little endian>}``; no other object type exists on the wire
(msgpack's extension types are refused). The schema of each message is in ``docs/deploy.md``:

- client -> server: ``hello`` {``token``?}, ``reset`` {``frames``, ``cameras``?, ``state``,
  ``seed``?}, ``infer`` {``step``, ``state``, ``frames``?};
- server -> client: ``hello`` (what the server expects and serves), ``chunk`` (actions,
  keypoints, timings), ``error`` {``message``}.

:func:`decode` checks the size limit, the version, the type and every array's dtype, shape
and byte count; what it refuses raises :class:`ProtocolError`, which the server answers
with an ``error`` message.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from kdil_studio.errors import KdilError

VERSION = 1
"""Protocol version; a message of another version is refused."""
MAX_MESSAGE_BYTES = 16 * 2**20
"""Default size limit of one message: two 640 x 480 RGB-D cameras with segmentation are about 4.3 MB."""
DTYPES = ("uint8", "uint16", "int16", "int32", "int64", "float32", "float64", "bool")
"""The array dtypes the wire carries."""
CLIENT_TYPES = ("hello", "reset", "infer")
SERVER_TYPES = ("hello", "chunk", "error")
MAX_DIMS = 4
"""Most dimensions of an array on the wire (an RGB image has 3)."""


class ProtocolError(KdilError):
    """A message that does not follow this protocol (answered with an ``error`` message)."""


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in DTYPES:
            raise ProtocolError(f"arrays of dtype {obj.dtype.name} are not sent; use one of {', '.join(DTYPES)}")
        arr = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
        return {"__nd__": 1, "dtype": obj.dtype.name, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise ProtocolError(f"cannot send a {type(obj).__name__}; messages hold maps, lists, numbers, strings and arrays")


def encode(kind: str, **fields: Any) -> bytes:
    """The msgpack bytes of a message ``{"v": VERSION, "type": kind, **fields}`` (numpy arrays inline)."""
    import msgpack

    return msgpack.packb({"v": VERSION, "type": kind, **fields}, default=_pack_default, use_bin_type=True)


def _array(d: Mapping[str, Any]) -> np.ndarray:
    dtype, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
    if dtype not in DTYPES:
        raise ProtocolError(f"array dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    if not isinstance(shape, list) or len(shape) > MAX_DIMS or \
            not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n for n in shape):
        raise ProtocolError(f"array shape must be a list of at most {MAX_DIMS} sizes >= 0, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError("array data must be bytes")
    want = math.prod(shape) * np.dtype(dtype).itemsize  # Python ints: no overflow
    if len(data) != want:
        raise ProtocolError(f"array of shape {shape} and dtype {dtype} needs {want} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape).astype(dtype)  # a writable copy


def _arrays(obj: Any, depth: int = 0) -> Any:
    if depth > 8:
        raise ProtocolError("message nested deeper than 8 levels")
    if isinstance(obj, dict):
        if "__nd__" in obj:
            return _array(obj)
        return {k: _arrays(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_arrays(v, depth + 1) for v in obj]
    return obj


def decode(data: bytes | str, types: tuple[str, ...], max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """The message in ``data`` with its arrays as numpy arrays (copies, native byte order).

    Raises:
        ProtocolError: text instead of bytes, over ``max_bytes``, not msgpack, not a map, another
            version, a type not in ``types``, or a malformed array.
    """
    import msgpack

    if not isinstance(data, bytes):
        raise ProtocolError("messages are binary msgpack frames, not text")
    if len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes is over the limit of {max_bytes}")
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True,
                              ext_hook=_refuse_ext)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several exception types for bad input
        raise ProtocolError(f"not a msgpack message ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"a message is a msgpack map, got {type(msg).__name__}")
    if msg.get("v") != VERSION:
        raise ProtocolError(f"protocol version {msg.get('v')!r} is not {VERSION}")
    if msg.get("type") not in types:
        raise ProtocolError(f"message type {msg.get('type')!r} is not one of {', '.join(types)}")
    return _arrays(msg)


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"msgpack extension type {code} is not part of the protocol")


def require(msg: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    """``msg[key]`` when it is a ``kind``; a ProtocolError naming the field otherwise."""
    value = msg.get(key)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        name = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ProtocolError(f"{msg.get('type')}: field {key!r} must be {name}, got {type(value).__name__}")
    return value


def require_array(msg: Mapping[str, Any], key: str, shape: tuple[int, ...], dtype: str = "float32") -> np.ndarray:
    """``msg[key]`` as an array of ``shape`` (``-1``: any size) cast to ``dtype``."""
    arr = require(msg, key, np.ndarray)
    if arr.ndim != len(shape) or any(w not in (-1, n) for w, n in zip(shape, arr.shape)):
        raise ProtocolError(f"{msg.get('type')}: {key} must have shape {shape}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ProtocolError(f"{msg.get('type')}: {key} must be numeric, got {arr.dtype}")
    out = arr.astype(dtype)
    if not np.all(np.isfinite(out)):
        raise ProtocolError(f"{msg.get('type')}: {key} has non-finite values")
    return out
