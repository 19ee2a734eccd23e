"""Wire format: msgpack, numpy arrays as raw bytes with dtype and shape.

Envelope (a msgpack map): v (protocol version), kind, run (run id), src (sender id),
t (iteration), phase, rnd (round or step), body (the payload). Both engines encode every
agent-to-agent payload through this module, so the in-process engine's byte counts are those
that would go on the wire and both engines see the same float bits.
"""

from __future__ import annotations

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
_EXT_NDARRAY = 1


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.hasobject:
            raise TypeError("object arrays cannot be sent")
        return msgpack.ExtType(_EXT_NDARRAY, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()]))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code, data):
    if code == _EXT_NDARRAY:
        dtype, shape, raw = msgpack.unpackb(data)
        return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()
    return msgpack.ExtType(code, data)


def _prepare(obj):
    """Replace numpy arrays and scalars by what _default would give, before packing.

    msgpack calls `default` for a numpy array only after slow probing (~15 us per array); converting
    the tree first gives the same bytes about 4x faster.
    """
    if isinstance(obj, dict):
        return {(int(k) if isinstance(k, np.integer) else k): _prepare(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return _default(obj)
    if isinstance(obj, list | tuple):
        return [_prepare(v) for v in obj]
    if isinstance(obj, np.integer | np.floating):
        return _default(obj)
    return obj


def pack(obj) -> bytes:
    return msgpack.packb(_prepare(obj), default=_default, use_bin_type=True)


def unpack(data: bytes, max_size: int | None = None):
    if max_size is not None and len(data) > max_size:
        raise ValueError(f"message of {len(data)} bytes exceeds the limit of {max_size}")
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)
