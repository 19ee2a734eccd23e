"""Wire format: msgpack, numpy arrays as raw bytes with dtype and shape.

Envelope (a msgpack map): v (protocol version), kind, run (run id), src (sender id),
t (iteration), phase, rnd (round or step), body (the payload). Both engines encode every
agent-to-agent payload through this module, so the in-process engine's byte counts are those
that would go on the wire and both engines see the same float bits.
"""

from __future__ import annotations

import msgpack
import numpy as np

PROTOCOL_VERSION = 2
_EXT_NDARRAY = 1


_HEADS: dict[tuple, bytes] = {}  # (dtype.str, shape) -> the ext data's bytes before the raw array bytes
_ARRAYS: dict[int, tuple] = {}  # len(ext data) -> (its bytes before the raw array bytes, dtype, shape): decoded before
_MEMO_MAX = 256  # entries of each memo (a peer sending ever new shapes must not grow them)
_PLAIN = frozenset({int, float, str, bytes, bool, type(None)})


def _array_ext(arr: np.ndarray) -> msgpack.ExtType:
    """ext 1 = packb([dtype.str, list(shape), raw bytes]); the part before the raw bytes depends on dtype and shape
    only, so it is packed once per (dtype, shape)."""
    key = (arr.dtype.str, arr.shape)
    head = _HEADS.get(key)
    raw = arr.tobytes()
    if head is None:
        data = msgpack.packb([arr.dtype.str, list(arr.shape), raw])
        if len(_HEADS) < _MEMO_MAX:
            _HEADS[key] = data[:len(data) - len(raw)]
        return msgpack.ExtType(_EXT_NDARRAY, data)
    return msgpack.ExtType(_EXT_NDARRAY, head + raw)


_PACKED_HEADS: dict[tuple, bytes] = {}  # (dtype.str, shape) -> the packed array's bytes before its raw bytes


def pack_array(arr: np.ndarray) -> bytes:
    """pack(arr) for a numeric array, the same bytes (the raw bytes in C order): the part before them (ext header,
    dtype, shape) packed once per (dtype, shape)."""
    key = (arr.dtype.str, arr.shape)
    head = _PACKED_HEADS.get(key)
    if head is None:
        full = pack(arr)
        head = full[:len(full) - arr.nbytes]
        if len(_PACKED_HEADS) < _MEMO_MAX:
            _PACKED_HEADS[key] = head
    return head + arr.tobytes()


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = obj if obj.ndim and obj.flags.c_contiguous and type(obj) is np.ndarray else np.ascontiguousarray(obj)
        if arr.dtype.hasobject:
            raise TypeError("object arrays cannot be sent")
        return _array_ext(arr)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code, data):
    if code == _EXT_NDARRAY:
        # An array of a length seen before whose bytes before the raw part are those of that one parses the same
        # way (same dtype, shape and raw length), so it skips the inner msgpack parse.
        seen = _ARRAYS.get(len(data))
        if seen is not None and data.startswith(seen[0]):
            return np.frombuffer(data, seen[1], offset=len(seen[0])).reshape(seen[2]).copy()
        obj = msgpack.unpackb(data)
        dtype, shape, raw = obj
        arr = np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()
        if (seen is None and type(obj) is list and type(dtype) is str and type(shape) is list and type(raw) is bytes
                and len(_ARRAYS) < _MEMO_MAX):  # [dtype, shape, raw]: the raw bytes are the tail of data
            _ARRAYS[len(data)] = (data[:len(data) - len(raw)], arr.dtype, arr.shape)
        return arr
    return msgpack.ExtType(code, data)


def _prepare(obj):
    """Replace numpy arrays and scalars by what _default would give, before packing.

    msgpack calls `default` for a numpy array only after slow probing; converting the tree first gives
    the same bytes faster (docs/BENCHMARKS.md, "Codec cost per message").
    """
    t = type(obj)
    if t in _PLAIN:
        return obj
    if t is np.ndarray:
        return _default(obj)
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


class TooManyArrays(ValueError):
    """unpack met more ext values (arrays) than max_arrays allows."""


def unpack(data: bytes, max_size: int | None = None, max_arrays: int | None = None):
    """max_arrays: raise TooManyArrays at the first ext value past it, before decoding the rest."""
    if max_size is not None and len(data) > max_size:
        raise ValueError(f"message of {len(data)} bytes exceeds the limit of {max_size}")
    if max_arrays is None:
        return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    left = max_arrays

    def counted(code, ext):
        nonlocal left
        left -= 1
        if left < 0:
            raise TooManyArrays(f"more than {max_arrays} arrays")
        return _ext_hook(code, ext)

    return msgpack.unpackb(data, ext_hook=counted, raw=False, strict_map_key=False)
