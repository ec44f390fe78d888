"""CDR (XCDR1, little endian) encoding of the few ``std_msgs`` types that
hrudder's topics use, by hand, for speed and so that no ROS is needed.

A message is a 4-byte encapsulation header (``00 01 00 00``: CDR, little
endian) followed by the fields; every primitive is aligned to its own size,
counted from the end of the header.  ``string`` is a ``uint32`` length that
counts its terminating NUL, then the bytes and the NUL; a sequence is a
``uint32`` count, then the elements.

| type | layout after the header |
|---|---|
| ``std_msgs/msg/Float32`` | ``float32 data`` |
| ``std_msgs/msg/String`` | ``string data`` |
| ``std_msgs/msg/Float64MultiArray`` | ``uint32 n_dim``, n_dim × (``string label``, ``uint32 size``, ``uint32 stride``), ``uint32 data_offset``, ``uint32 n``, pad to 8, n × ``float64`` |

The tests check these bytes against ``rclpy.serialization.serialize_message``
(except the padding, which Fast-CDR leaves uninitialised and we write as
zeros) and the values against ``mcap-ros2-support``'s decoder.
"""

from __future__ import annotations

import struct

import numpy as np

HEADER = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_F32 = struct.Struct("<f")


class CdrError(ValueError):
    """Bytes that are not a CDR message of the expected type."""


def _check_header(data: bytes, what: str) -> None:
    if len(data) < 4 or data[:2] != HEADER[:2]:
        raise CdrError(f"{what}: not little-endian XCDR1 (encapsulation header {bytes(data[:4]).hex() or 'missing'})")


def _align(offset: int, size: int) -> int:
    """``offset`` (from the buffer start) rounded up so that ``offset - 4`` is a multiple of ``size``."""
    return offset + (-(offset - 4) % size)


def _string(data: bytes, offset: int, what: str) -> tuple[str, int]:
    offset = _align(offset, 4)
    (length,) = _U32.unpack_from(data, offset)
    offset += 4
    if length == 0 or offset + length > len(data):
        raise CdrError(f"{what}: string of length {length} does not fit the message")
    return bytes(data[offset : offset + length - 1]).decode("utf-8"), offset + length


def decode_float32(data: bytes) -> float:
    _check_header(data, "std_msgs/msg/Float32")
    if len(data) < 8:
        raise CdrError(f"std_msgs/msg/Float32: {len(data)} bytes, needs 8")
    return _F32.unpack_from(data, 4)[0]


def encode_float32(value: float) -> bytes:
    return HEADER + _F32.pack(value)


def decode_string(data: bytes) -> str:
    _check_header(data, "std_msgs/msg/String")
    return _string(data, 4, "std_msgs/msg/String")[0]


def encode_string(text: str) -> bytes:
    raw = text.encode("utf-8") + b"\x00"
    return HEADER + _U32.pack(len(raw)) + raw


#: The last layout decoded: (its bytes after the header, where it ends, its dims).  A
#: topic's messages share one layout, so comparing bytes skips parsing it (4x faster).
_last_layout: tuple[bytes, int, list] = (b"", 0, [])


def decode_float64_multiarray(data: bytes) -> tuple[list[tuple[str, int, int]], np.ndarray]:
    """``(dims, values)``: the layout's ``[(label, size, stride)]`` and ``data`` as a float64 array (a copy)."""
    global _last_layout
    layout, end, dims = _last_layout
    if end and data[4:end] == layout and len(data) >= end + 4 and data[:2] == HEADER[:2]:
        (n,) = _U32.unpack_from(data, end)
        offset = _align(end + 4, 8)
        if n and offset + 8 * n <= len(data):
            return list(dims), np.frombuffer(data, "<f8", n, offset).copy()
    what = "std_msgs/msg/Float64MultiArray"
    _check_header(data, what)
    try:
        (n_dim,) = _U32.unpack_from(data, 4)
        offset = 8
        dims = []
        for _ in range(n_dim):
            label, offset = _string(data, offset, what)
            offset = _align(offset, 4)
            size, stride = struct.unpack_from("<II", data, offset)
            offset += 8
            dims.append((label, size, stride))
        (n,) = struct.unpack_from("<xxxxI", data, _align(offset, 4))  # data_offset, then the count
        _last_layout = (bytes(data[4 : _align(offset, 4) + 4]), _align(offset, 4) + 4, dims)
        if n == 0:  # writers differ in whether they pad after an empty sequence
            return dims, np.empty(0, np.float64)
        offset = _align(_align(offset, 4) + 8, 8)
        if offset + 8 * n > len(data):
            raise CdrError(f"{what}: {n} values do not fit in {len(data)} bytes")
        return dims, np.frombuffer(data, "<f8", n, offset).astype(np.float64)
    except struct.error as err:
        raise CdrError(f"{what}: truncated message ({len(data)} bytes): {err}") from None


def encode_float64_multiarray(values, dims: tuple[tuple[str, int, int], ...] = ()) -> bytes:
    """The CDR bytes of a ``Float64MultiArray`` with ``layout.dim = dims`` and ``data = values``."""
    out = bytearray(HEADER)
    out += _U32.pack(len(dims))
    for label, size, stride in dims:
        out += b"\x00" * (-(len(out) - 4) % 4)
        raw = label.encode("utf-8") + b"\x00"
        out += _U32.pack(len(raw)) + raw
        out += b"\x00" * (-(len(out) - 4) % 4)
        out += struct.pack("<II", size, stride)
    out += b"\x00" * (-(len(out) - 4) % 4)
    values = np.ascontiguousarray(values, dtype="<f8")
    out += struct.pack("<II", 0, values.size)
    out += b"\x00" * (-(len(out) - 4) % 8)  # Fast-CDR aligns an empty sequence too
    out += values.tobytes()
    return bytes(out)
