"""Serialized multi-arrays without rclpy: the CDR bytes of Float32/Int32MultiArray, both ways.

The tick traffic takes this path because rclpy's conversion between Python objects and C
structs costs more than the rest of a message's handling. `codecs.raw_supported()` checks once
that these bytes equal what the middleware's own serializer writes.

A header entry of a multi-array is a `(label, size, stride)` triple with stride 0; the body's
dimensions follow with the usual row-major strides.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Sequence

import numpy as np

from dhc_msgs_py.values import MessageError

UINT32_MAX = 2**32 - 1

Triple = tuple[str, int, int]  # (label, size, stride) of one MultiArrayDimension


def header_triples(fields: Sequence[tuple[str, int]]) -> list[Triple]:
    out = []
    for label, value in fields:
        if not 0 <= int(value) <= UINT32_MAX:
            raise ValueError(f"header field '{label}' must fit in uint32, got {value}")
        out.append((label, int(value), 0))
    return out


def body_triples(fields: Sequence[tuple[str, int]]) -> list[Triple]:
    sizes = [int(s) for _, s in fields]
    strides = []
    stride = 1
    for size in reversed(sizes):
        stride *= size
        strides.append(stride)
    strides.reverse()
    return [(lab, s, st) for (lab, _), s, st in zip(fields, sizes, strides, strict=True)]


CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: plain CDR, little endian

_U32 = struct.Struct("<I")

_DIM_TAIL = struct.Struct("<II")


class _Dim:
    """Stand-in for MultiArrayDimension."""

    __slots__ = ("label", "size", "stride")

    def __init__(self, label: str, size: int, stride: int):
        self.label, self.size, self.stride = label, size, stride


class _Layout:
    __slots__ = ("data_offset", "dim")

    def __init__(self, dim: list, data_offset: int):
        self.dim, self.data_offset = dim, data_offset


class RawMultiArray:
    """A serialized Float32/Int32MultiArray read back: `layout.dim` and `data` (a read-only numpy view)."""

    __slots__ = ("data", "layout")

    def __init__(self, layout: _Layout, data: np.ndarray):
        self.layout, self.data = layout, data


@functools.cache
def _little(dtype) -> np.dtype:
    return np.dtype(dtype).newbyteorder("<")


@functools.lru_cache(maxsize=256)
def _label_bytes(label: str) -> bytes:
    text = label.encode() + b"\0"
    return _U32.pack(len(text)) + text + b"\0" * (-len(text) % 4)


def serialize_multiarray(triples: Sequence[Triple], data, dtype) -> bytes:
    """CDR bytes of a Float32MultiArray (`dtype` float32) or Int32MultiArray (int32) with these dims."""
    parts = [CDR_LE, _U32.pack(len(triples))]
    for label, size, stride in triples:
        parts.append(_label_bytes(label))
        parts.append(_DIM_TAIL.pack(size, stride))
    values = np.ascontiguousarray(data, dtype=_little(dtype))
    parts.append(_DIM_TAIL.pack(0, values.size))  # data_offset, then the sequence length
    parts.append(values.tobytes())
    return b"".join(parts)


def parse_multiarray(raw: bytes, dtype, kind: str = "message") -> RawMultiArray:
    """Read serialized Float32MultiArray / Int32MultiArray bytes; `MessageError` if they are not one."""
    try:
        if raw[:4] != CDR_LE:
            raise MessageError(kind, "encoding", f"not little-endian CDR (header {bytes(raw[:4]).hex()})")
        pos = 4
        (n,) = _U32.unpack_from(raw, pos)
        pos += 4
        if n > 4096:
            raise MessageError(kind, "layout.dim", f"{n} entries")
        dims = []
        for _ in range(n):
            (length,) = _U32.unpack_from(raw, pos)
            pos += 4
            if length < 1 or pos + length > len(raw):
                raise MessageError(kind, "layout.dim", "truncated label")
            label = bytes(raw[pos : pos + length - 1]).decode()
            pos += length + (-length % 4)
            size, stride = _DIM_TAIL.unpack_from(raw, pos)
            pos += 8
            dims.append(_Dim(label, size, stride))
        offset, count = _DIM_TAIL.unpack_from(raw, pos)
        pos += 8
        item = _little(dtype)
        if pos + count * item.itemsize > len(raw):
            raise MessageError(kind, "data", f"{count} values declared, {len(raw) - pos} bytes left")
        data = np.frombuffer(raw, dtype=item, count=count, offset=pos)
    except (struct.error, UnicodeDecodeError, ValueError) as err:
        if isinstance(err, MessageError):
            raise
        raise MessageError(kind, "encoding", f"unreadable serialized message ({err})") from None
    return RawMultiArray(_Layout(dims, offset), data)
