"""SocketCAN with the raw-frame fast path: python-can's ``SocketcanBus`` plus ``send_raw`` / ``recv_raw``.

On the robot (``can0``; ``vcan0`` in CI) the drive pair talks through python-can's SocketCAN bus.
Its frame path builds a ``can.Message`` for every frame and asks ``select()`` before every
send and every receive: a control cycle (two commands and a SYNC out, two feedbacks in) costs
about ten system calls and five message objects, on the computer where every microsecond of a
cycle counts. :class:`SocketcanRawBus` is that same bus (socket set-up, kernel filters,
loopback and own-message options, error frames, periodic tasks, shutdown: all python-can's) with
the two methods of :class:`~spray_hil.drivers.transport.SupportsRawFrames` on the same socket:

* :meth:`~SocketcanRawBus.send_raw`: one ``send`` per frame (SocketCAN takes one frame per write),
  non-blocking: a full transmit queue raises at once, as python-can's ``send`` does with its
  default timeout of 0.
* :meth:`~SocketcanRawBus.recv_raw`: every frame already queued (``recvmsg`` until the socket has
  no more, at most :data:`BATCH_MAX` a call, so a flood cannot hold the caller), waiting in
  ``select`` only when none is; :meth:`~SocketcanRawBus.recv_raw_upto` stops after as many frames
  as the caller still waits for (:class:`~spray_hil.drivers.transport.SupportsBoundedRead`). Each
  frame keeps the kernel's receive stamp (``SO_TIMESTAMPNS``, CLOCK_REALTIME), the stamp the hub's
  binary link carries too.

* :meth:`~SocketcanRawBus.recv_records_into`, :meth:`~SocketcanRawBus.unread_records`,
  :meth:`~SocketcanRawBus.send_records` (:class:`~spray_hil.drivers.transport.SupportsRecords`):
  the compiled real-time cycle's bytes (``drivers/cycle_lane.py``), each frame as the hub's link
  carries it — its ``can_frame`` fields and the kernel's receive stamp in one 24-byte record — so
  the one compiled cycle serves the robot's bus as it serves the hub's.

Frames are :data:`~spray_hil.frames.RawFrame` tuples, SocketCAN's ``struct can_frame`` fields in
its order. Kernel filters (``CAN_RAW_FILTER``) apply as before; should the kernel refuse them,
python-can falls back to filtering in ``recv``, which this path does not do: the driver then sees
frames it ignores (more work, the same result). A CAN FD frame (only with ``fd=True``) is not a
``RawFrame`` and is skipped, counted in :attr:`~SocketcanRawBus.skipped_fd_frames`.
"""

from __future__ import annotations

import select
import socket
import struct
from collections.abc import Iterable
from typing import Final

import can
from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import RECEIVED_ANCILLARY_BUFFER_SIZE, RECEIVED_TIMESTAMP_STRUCT, SocketcanBus

from spray_hil.frames import RawFrame

__all__ = ["BATCH_MAX", "CAN_FRAME", "CAN_MTU", "RECORD", "RECORDS_PER_READ", "SocketcanRawBus", "pack_can_frame", "unpack_can_frame"]

#: ``struct can_frame``: can_id (with the EFF/RTR/ERR flag bits), len, __pad, __res0, len8_dlc, data[8];
#: len8_dlc written as python-can writes it (the length again; the kernel reads it only for dlc 9..15)
CAN_FRAME: Final = struct.Struct("=IB2xB8s")
CAN_MTU: Final = CAN_FRAME.size  # 16
#: frames one :meth:`SocketcanRawBus.recv_raw` takes at most (the driver calls again for more)
BATCH_MAX: Final = 64
#: a frame as a compiled cycle's record (spray_hil.raw_codec_kernel.HUB_RECORD; the hub's binary link's
#: layout): can_id, len, 3 bytes zero, the receive stamp (CLOCK_REALTIME ns), data[8] — a RawFrame packed
RECORD: Final = struct.Struct("<IB3xq8s")
#: the answers a compiled cycle waits for: a read for records stops after as many (one recvmsg each)
RECORDS_PER_READ: Final = 2


def pack_can_frame(can_id: int, data: bytes) -> bytes:
    """The ``struct can_frame`` of a standard-id data frame ``(id, payload)`` (pure; the payload is zero-padded)."""
    n = len(data)
    return CAN_FRAME.pack(can_id, n, n, data)


def unpack_can_frame(buffer: bytes, stamp_ns: int) -> RawFrame | None:
    """A received ``struct can_frame`` as a :data:`~spray_hil.frames.RawFrame` stamped ``stamp_ns``; None for
    anything of another size (a CAN FD frame). The length field is passed on as it is: the driver
    refuses one over 8, as it refuses any frame classical CAN cannot carry."""
    if len(buffer) != CAN_MTU:
        return None
    can_id, length, _len8_dlc, data = CAN_FRAME.unpack(buffer)
    return can_id, length, stamp_ns, data


def _stamp_ns(ancillary: list[tuple[int, int, bytes]]) -> int:
    """The kernel's receive stamp (CLOCK_REALTIME ns) from ``recvmsg``'s ancillary data; 0 without one."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == constants.SO_TIMESTAMPNS and len(data) >= RECEIVED_TIMESTAMP_STRUCT.size:
            seconds, nanoseconds = RECEIVED_TIMESTAMP_STRUCT.unpack_from(data)
            return seconds * 1_000_000_000 + nanoseconds
    return 0


class SocketcanRawBus(SocketcanBus):  # type: ignore[misc]  # python-can's class is untyped in places
    """python-can's SocketCAN bus with the raw-frame fast path (see the module docstring)."""

    skipped_fd_frames: int = 0
    #: the compiled cycle's records (size, data offset, stamp offset): the hub link's layout
    record_layout: tuple[int, int, int] = (RECORD.size, 16, 8)
    record_struct = RECORD
    _unread: tuple[RawFrame, ...] = ()

    def recv_records_into(self, buf: memoryview) -> int:
        """The frames already received, as records in ``buf`` without waiting: their bytes (at most
        :data:`RECORDS_PER_READ` frames, one ``recvmsg`` each: a later heartbeat stays queued for the next
        read); −1 while frames given back (:meth:`unread_records`) wait: read those the ordinary way."""
        if self._unread:
            return -1
        recvmsg = self.socket.recvmsg
        size = RECORD.size
        n = 0
        while n < RECORDS_PER_READ * size and n + size <= len(buf):
            try:
                buffer, ancillary, _flags, _addr = recvmsg(constants.CANFD_MTU, RECEIVED_ANCILLARY_BUFFER_SIZE,
                                                           socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            except OSError as exc:
                raise can.CanOperationError(f"{self.channel_info}: failed to receive: {exc.strerror}", exc.errno) from exc
            frame = unpack_can_frame(buffer, _stamp_ns(ancillary))
            if frame is None:
                if not buffer:  # a CAN socket never reads empty; a closed stand-in (tests) does
                    raise can.CanOperationError(f"{self.channel_info}: the socket was closed")
                self.skipped_fd_frames += 1
                continue
            RECORD.pack_into(buf, n, *frame)
            n += size
        return n

    def unread_records(self, data: memoryview) -> None:
        """Records back in front: the next :meth:`recv_raw` returns their frames first, in order."""
        self._unread = (*RECORD.iter_unpack(data), *self._unread)

    def send_records(self, data: memoryview) -> None:
        """Records' frames in order, one write each, without waiting (:meth:`send_raw`'s errors)."""
        for can_id, length, _stamp, payload in RECORD.iter_unpack(data):
            self._send_frame(CAN_FRAME.pack(can_id, length, length, payload))

    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Standard-id data frames ``(arbitration_id, data)`` in order, one write each, without waiting.

        The caller vouches for them (11-bit id, at most 8 bytes: the protocol codec made them).
        Raises ``can.CanOperationError`` when the kernel refuses one (a full transmit queue, the
        interface down); the frames before it have left.
        """
        for can_id, data in frames:
            self._send_frame(pack_can_frame(can_id, data))

    def _send_frame(self, frame: bytes) -> None:
        """One ``struct can_frame`` written without waiting; ``can.CanOperationError`` when the kernel refuses it."""
        try:
            sent = self.socket.send(frame, socket.MSG_DONTWAIT)
        except BlockingIOError as exc:
            raise can.CanOperationError(f"{self.channel_info}: transmit buffer full", exc.errno) from exc
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: failed to transmit: {exc.strerror}", exc.errno) from exc
        if sent != CAN_MTU:
            raise can.CanOperationError(f"{self.channel_info}: the kernel took {sent} of a frame's {CAN_MTU} bytes")

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        """Every frame already received (at most :data:`BATCH_MAX`), waiting up to ``timeout`` s for the first.

        ``[]`` on a timeout. Raises ``can.CanOperationError`` when the socket fails or is closed.
        """
        return self.recv_raw_upto(timeout, BATCH_MAX)

    def recv_raw_upto(self, timeout: float | None, max_frames: int) -> list[RawFrame]:
        """:meth:`recv_raw`, stopping after ``max_frames`` frames (1 to :data:`BATCH_MAX`); the rest stay queued.

        Why: SocketCAN hands over one frame per ``recvmsg``, so reading "everything queued" ends with
        a call that finds the socket empty — a system call and a Python exception, every cycle, for
        nothing. The driver knows how many answers it still waits for and asks for that many; a
        frame that came after them (a heartbeat) is read first in the next cycle.
        """
        max_frames = min(max(int(max_frames), 1), BATCH_MAX)
        sock = self.socket
        recvmsg = sock.recvmsg
        out: list[RawFrame] = []
        if self._unread:  # frames a compiled cycle gave back come first
            out.extend(self._unread[:max_frames])
            self._unread = self._unread[max_frames:]
        waited = False
        while len(out) < max_frames:
            try:
                buffer, ancillary, _flags, _addr = recvmsg(constants.CANFD_MTU, RECEIVED_ANCILLARY_BUFFER_SIZE,
                                                           socket.MSG_DONTWAIT)
            except BlockingIOError:
                # the socket is asked first and waited on only when it has nothing: the real-time loop
                # reads answers that arrived while it slept, so the wait would be a system call for nothing
                if out or waited or timeout == 0:
                    break
                waited = True
                try:
                    ready, _, _ = select.select([sock], [], [], timeout)
                except (OSError, ValueError) as exc:
                    raise can.CanOperationError(f"{self.channel_info}: failed to receive: {exc}") from exc
                if not ready:
                    break
                continue
            except OSError as exc:
                raise can.CanOperationError(f"{self.channel_info}: failed to receive: {exc.strerror}", exc.errno) from exc
            frame = unpack_can_frame(buffer, _stamp_ns(ancillary))
            if frame is not None:
                out.append(frame)
            elif not buffer:  # a CAN socket never reads empty; a closed stand-in (tests) does
                raise can.CanOperationError(f"{self.channel_info}: the socket was closed")
            else:
                self.skipped_fd_frames += 1
        return out

