"""The hub's binary link: fixed 24-byte frame records instead of socketcand's ASCII (pure).

A client opens a socketcand session as usual (``< hi >``, ``< open CHANNEL >``) and then asks
for ``< sprayhub-binary >``; after the hub's ``< ok >`` both directions carry only records::

    offset size  field
    0      4     can_id, little-endian u32: 29-bit id | EFF 0x8000_0000 | RTR 0x4000_0000 | ERR 0x2000_0000
    4      1     dlc (0..8)
    5      3     reserved, zero
    8      8     timestamp_ns, little-endian i64, CLOCK_REALTIME: from a client its send time
                 (0: none), from the hub the frame's time on the bus (see below)
    16     8     data, zero-padded to 8 bytes

The flag bits are SocketCAN's (``linux/can.h``), so a record maps one-to-one onto a
``struct can_frame``. Why not ASCII: parsing ``< frame 123 1700000000.000000 DEADBEEF >`` costs
tens of microseconds per frame in Python on each side of every hop, and the fixed size lets a
reader split a batch with one ``struct.iter_unpack``. Several records written in one ``send``
reach the hub as one wake-up, which is how a control cycle's SYNC and commands travel.

The hub's stamp is the frame's time on the bus: a client's send stamp where it gave one (not
older than a second), else the hub's time as it routed the frame, or with wire emulation the end
of the frame on the emulated wire. A virtual drive latches its encoder at a SYNC's stamp, as a
real one latches at the SYNC on its wire: the hub's own scheduling delays are not physics.
"""

from __future__ import annotations

import struct
from typing import Final

from spray_hil.frames import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, CanFrame

RECORD: Final = struct.Struct("<IB3xq8s")
RECORD_SIZE: Final = RECORD.size  # 24
EFF_FLAG: Final = CAN_EFF_FLAG
RTR_FLAG: Final = CAN_RTR_FLAG
ERR_FLAG: Final = CAN_ERR_FLAG
#: the socketcand command that switches a session to records
BINARY_COMMAND: Final = b"< sprayhub-binary >"


def pack_fields(can_id: int, data: bytes, extended: bool, remote: bool, error: bool, timestamp_ns: int = 0,
                remote_dlc: int = 0) -> bytes:
    """One record from plain fields; a remote frame carries its requested length in ``dlc``."""
    flags = (EFF_FLAG if extended else 0) | (RTR_FLAG if remote else 0) | (ERR_FLAG if error else 0)
    return RECORD.pack(can_id | flags, remote_dlc if remote else len(data), timestamp_ns, data)


def encode_record(frame: CanFrame, remote_dlc: int = 0) -> bytes:
    """A :class:`CanFrame` as one 24-byte record."""
    return pack_fields(frame.arbitration_id, frame.data, frame.is_extended_id, frame.is_remote_frame,
                       frame.is_error_frame, frame.timestamp_ns, remote_dlc)


def decode_record(record: bytes | memoryview, timestamp_ns: int | None = None) -> tuple[CanFrame, int]:
    """One record as ``(frame, dlc)`` (``timestamp_ns`` overrides the record's stamp)."""
    raw_id, dlc, ts, data = RECORD.unpack(record)
    return frame_of(raw_id, dlc, ts if timestamp_ns is None else timestamp_ns, data), dlc


def frame_of(raw_id: int, dlc: int, timestamp_ns: int, data: bytes) -> CanFrame:
    """The :class:`CanFrame` of one unpacked record; :class:`FrameError` for what CAN cannot carry."""
    return CanFrame.from_raw(raw_id, dlc, data, timestamp_ns)


def split_records(buffer: bytes | bytearray) -> tuple[list[tuple[int, int, int, bytes]], int]:
    """Whole records at the start of ``buffer`` as raw tuples, and how many bytes they took."""
    usable = len(buffer) - len(buffer) % RECORD_SIZE
    if usable == 0:
        return [], 0
    return list(RECORD.iter_unpack(memoryview(buffer)[:usable])), usable
