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
| ``diagnostic_msgs/msg/DiagnosticArray`` | ``int32 sec``, ``uint32 nanosec``, ``string frame_id``, ``uint32 n``, n × (``byte level``, ``string name``, ``string message``, ``string hardware_id``, ``uint32 m``, m × (``string key``, ``string value``)) |

The tests check these bytes against ``rclpy.serialization.serialize_message``
(except the padding, which Fast-CDR leaves uninitialised and we write as
zeros) and the values against ``mcap-ros2-support``'s decoder.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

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


def _put_string(out: bytearray, text: str) -> None:
    out += b"\x00" * (-(len(out) - 4) % 4)
    raw = text.encode("utf-8") + b"\x00"
    out += _U32.pack(len(raw)) + raw


def _put_u32(out: bytearray, value: int) -> None:
    out += b"\x00" * (-(len(out) - 4) % 4)
    out += _U32.pack(value)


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
        _put_string(out, label)
        _put_u32(out, size)
        _put_u32(out, stride)
    out += b"\x00" * (-(len(out) - 4) % 4)
    values = np.ascontiguousarray(values, dtype="<f8")
    out += struct.pack("<II", 0, values.size)
    out += b"\x00" * (-(len(out) - 4) % 8)  # Fast-CDR aligns an empty sequence too
    out += values.tobytes()
    return bytes(out)


class DiagnosticStatus(NamedTuple):
    """One ``diagnostic_msgs/msg/DiagnosticStatus``; ``values`` its ``(key, value)`` pairs."""

    level: int
    name: str
    message: str = ""
    hardware_id: str = ""
    values: tuple[tuple[str, str], ...] = ()


class DiagnosticArray(NamedTuple):
    """A ``diagnostic_msgs/msg/DiagnosticArray``: the header's stamp (ns) and frame, and the statuses."""

    stamp_ns: int
    frame_id: str
    status: tuple[DiagnosticStatus, ...]


def decode_diagnostic_array(data: bytes) -> DiagnosticArray:
    what = "diagnostic_msgs/msg/DiagnosticArray"
    _check_header(data, what)

    def u32(offset: int) -> tuple[int, int]:
        offset = _align(offset, 4)
        return _U32.unpack_from(data, offset)[0], offset + 4

    try:
        sec, nanosec = struct.unpack_from("<iI", data, 4)
        frame_id, offset = _string(data, 12, what)
        n, offset = u32(offset)
        statuses = []
        for _ in range(n):
            level = data[offset]
            name, offset = _string(data, offset + 1, what)
            message, offset = _string(data, offset, what)
            hardware_id, offset = _string(data, offset, what)
            m, offset = u32(offset)
            values = []
            for _ in range(m):
                key, offset = _string(data, offset, what)
                value, offset = _string(data, offset, what)
                values.append((key, value))
            statuses.append(DiagnosticStatus(level, name, message, hardware_id, tuple(values)))
    except (struct.error, IndexError) as err:
        raise CdrError(f"{what}: truncated message ({len(data)} bytes): {err}") from None
    return DiagnosticArray(sec * 1_000_000_000 + nanosec, frame_id, tuple(statuses))


def encode_diagnostic_array(statuses, stamp_ns: int = 0, frame_id: str = "") -> bytes:
    """The CDR bytes of a ``DiagnosticArray`` of ``statuses`` (:class:`DiagnosticStatus`)."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    out = bytearray(HEADER)
    out += struct.pack("<iI", sec, nanosec)
    _put_string(out, frame_id)
    _put_u32(out, len(statuses))
    for s in statuses:
        out.append(s.level)
        _put_string(out, s.name)
        _put_string(out, s.message)
        _put_string(out, s.hardware_id)
        _put_u32(out, len(s.values))
        for key, value in s.values:
            _put_string(out, key)
            _put_string(out, value)
    return bytes(out)
