"""Writing serialized ROS 2 messages from numpy directly: the package's one CDR writer.

What ``rclpy.serialization.serialize_message`` gives (and ``Publisher.publish(bytes)`` takes)
under rmw_fastrtps_cpp: the 4-byte encapsulation header ``00 01 00 00`` (plain CDR, XCDR1,
little-endian), then the fields in declaration order, nested messages inlined. Each primitive
is aligned to its own size (1, 4 or 8 here) relative to the start of the body, i.e. after the
header; a string is its ``uint32`` length (terminating NUL included), its UTF-8 bytes and the
NUL; a sequence is its ``uint32`` count, then its elements (a float64 sequence's first element
8-aligned, a ``uint8`` one not aligned).

Padding: rclpy leaves the alignment padding uninitialised (whatever its buffer held: the bytes
vary from call to call); this writer writes zeros there and records every padding run
(:attr:`CdrWriter.padding`), so tests compare with ``serialize_message`` outside the padding
and the bytes published are deterministic.

The builders using it: :func:`msg_adapters.markers.marker_array_cdr`,
:func:`msg_adapters.quaternion_stamped.quaternion_stamped_cdr`,
:func:`msg_adapters.ellipsoid.spd_matrix_cdr` (and its two named forms),
:func:`msg_adapters.feasible_set.feasible_set_cdr`.
"""

from __future__ import annotations

import struct
from typing import Any

from msg_adapters._common import FloatArray

#: Encapsulation header of little-endian plain CDR (what rmw_fastrtps_cpp writes).
CDR_LE = b'\x00\x01\x00\x00'
I32_U32 = struct.Struct('<iI')
U32 = struct.Struct('<I')
U32_U32 = struct.Struct('<II')
F64_4 = struct.Struct('<4d')
F64_10 = struct.Struct('<10d')
F32_4 = struct.Struct('<4f')
_ZEROS = bytes(8)
_HEADER_LEN = len(CDR_LE)


class CdrWriter:
    """Little-endian plain CDR (XCDR1) of fields written in declaration order (module
    docstring): each primitive aligned to its own size, relative to the start of the body
    (after the 4-byte encapsulation header)."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE)
        #: (offset, length) of every padding run written (tests)
        self.padding: list[tuple[int, int]] = []

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - _HEADER_LEN) % n
        if pad:
            self.padding.append((len(self.buf), pad))
            self.buf += _ZEROS[:pad]

    def pack(self, fmt: struct.Struct, alignment: int, *values: Any) -> None:
        self.align(alignment)
        self.buf += fmt.pack(*values)

    def string(self, text: str) -> None:
        """``text`` as a CDR string. rclpy copies a ``str`` into the C message as a C string
        (``rosidl_runtime_c__String__assign``: up to the first NUL), so a NUL inside ``text``
        ends it here too: the same bytes, the same string a subscriber receives."""
        raw = text.encode('utf-8')
        if b'\x00' in raw:
            raw = raw[:raw.index(b'\x00')]
        self.pack(U32, 4, len(raw) + 1)
        self.buf += raw
        self.buf += b'\x00'

    def boolean(self, value: bool) -> None:
        self.buf += b'\x01' if value else b'\x00'

    def header(self, sec: int, nanosec: int, frame_id: str) -> None:
        """A ``std_msgs/Header``: ``stamp`` (int32 sec, uint32 nanosec), ``frame_id``."""
        self.pack(I32_U32, 4, sec, nanosec)
        self.string(frame_id)

    def f64_block(self, a: FloatArray) -> None:
        """The elements of ``a`` as consecutive float64 in C order, 8-aligned if any (the body
        of a float64 sequence or of a sequence of ``geometry_msgs/Point``)."""
        if a.size:
            self.align(8)
            self.buf += a.astype('<f8', copy=False).tobytes()

    def extend(self, part: CdrWriter, alignment: int) -> None:
        """Append the body of ``part`` (a writer of its own, written from body offset 0: a
        constant piece written once), ``alignment``-aligned: its largest alignment, so that its
        bytes are the same at this offset as where it was written."""
        self.align(alignment)
        base = len(self.buf) - _HEADER_LEN
        self.padding += [(start + base, n) for start, n in part.padding]
        self.buf += memoryview(part.buf)[_HEADER_LEN:]

    def u8_sequence(self, data: bytes) -> None:
        """A ``uint8[]``: its count, then the bytes (no alignment)."""
        self.pack(U32, 4, len(data))
        self.buf += data
