"""``sprayhub``: a python-can interface for the spray-hil hub's binary link.

Registered through python-can's ``can.interface`` entry point, so any python-can program can
use it: ``can.Bus(interface="sprayhub", channel="can0", host="127.0.0.1", port=...)``.
It speaks the hub's socketcand handshake, then switches to fixed-size binary records
(:mod:`spray_hil.virtual_bus.fastlink`). Compared with python-can's ``socketcand`` client it
saves the ASCII formatting and parsing on every frame, turns Nagle off, and can put several
frames into one write (:meth:`SprayHubBus.batch`), which the hub then handles in one wake-up.
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

import can

from spray_hil.frames import RawFrame
from spray_hil.hil_config import SOCKETCAND_DEFAULT_PORT
from spray_hil.virtual_bus.local_link import connect_local
from spray_hil.virtual_bus.fastlink import (
    BINARY_COMMAND,
    EFF_FLAG,
    ERR_FLAG,
    RECORD,
    RECORD_SIZE,
    RTR_FLAG,
)

_ID_MASK = 0x1FFF_FFFF
_RECV_BYTES = 64 * RECORD_SIZE


def filter_words(can_filters: can.typechecking.CanFilters) -> list[tuple[int, int]]:
    """python-can's filters as SocketCAN's ``(id word, mask)`` pairs, the form the hub's channels apply.

    A filter with an ``extended`` key matches only frames of that id kind; without it, both.
    """
    words = []
    for f in can_filters:
        word, mask = int(f["can_id"]) & _ID_MASK, int(f["can_mask"]) & _ID_MASK
        if "extended" in f:
            mask |= EFF_FLAG
            word |= EFF_FLAG if f["extended"] else 0  # type: ignore[typeddict-item]
        words.append((word, mask))
    return words


def filter_command(can_filters: can.typechecking.CanFilters) -> bytes:
    """python-can's filters as the hub's ``< sprayhub-filter WORD:MASK ... >`` (:func:`filter_words`)."""
    words = " ".join(f"{word:X}:{mask:X}" for word, mask in filter_words(can_filters))
    return f"< sprayhub-filter {words} >".encode("ascii")


class SprayHubBus(can.BusABC):
    """A CAN channel of the spray-hil hub over its binary link (its local socket, or TCP)."""

    def __init__(self, channel: str = "can0", host: str = "127.0.0.1", port: int = SOCKETCAND_DEFAULT_PORT,
                 connect_timeout: float = 5.0, can_filters: can.typechecking.CanFilters | None = None,
                 local_socket: bool = True, **kwargs: Any) -> None:
        self.channel = channel
        # a hub on this machine is reached through its local socket when it has one
        # (virtual_bus/local_link.py); ``local_socket=False`` keeps to TCP
        sock = connect_local(host, int(port), connect_timeout) if local_socket else None
        self.link = "tcp" if sock is None else "unix"
        self.channel_info = f"sprayhub on {channel}@{host}:{port}" + ("" if sock is None else " (local socket)")
        if sock is None:
            try:
                sock = socket.create_connection((host, int(port)), timeout=connect_timeout)
            except OSError as exc:
                raise can.CanInitializationError(f"{self.channel_info}: cannot connect: {exc}") from exc
        self._sock = sock
        self._pending = bytearray()
        self._queue: deque[can.Message] = deque()
        self._batch: list[bytes] | None = None
        self._closed = False
        try:
            if self.link == "tcp":
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect(b"< hi >")
            sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect(b"< ok >")
            if can_filters:
                # the hub filters, as a SocketCAN raw socket does in the kernel: a flood on an id
                # this client does not listen to costs it nothing (python-can filters again on recv())
                sock.sendall(filter_command(can_filters))
                self._expect(b"< ok >")
            sock.sendall(BINARY_COMMAND)
            self._expect(b"< ok >")
        except (OSError, can.CanError) as exc:
            sock.close()
            raise can.CanInitializationError(f"{self.channel_info}: handshake failed: {exc}") from exc
        sock.settimeout(None)
        sock.setblocking(False)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _expect(self, reply: bytes) -> None:
        # read exactly through the reply's closing '>': records may follow in the same segment
        while b">" not in self._pending:
            chunk = self._sock.recv(256)
            if not chunk:
                raise can.CanOperationError(f"hub closed the connection while we waited for {reply!r}")
            self._pending += chunk
        end = self._pending.index(b">") + 1
        got = bytes(self._pending[:end]).strip()
        del self._pending[:end]
        if got != reply:
            raise can.CanOperationError(f"expected {reply!r} from the hub, got {got[:80]!r}")

    # -------------------------------------------------------------- python-can surface
    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = (EFF_FLAG if msg.is_extended_id else 0) | (RTR_FLAG if msg.is_remote_frame else 0) | (
            ERR_FLAG if msg.is_error_frame else 0)
        data = b"" if msg.is_remote_frame else bytes(msg.data)
        record = RECORD.pack(msg.arbitration_id | flags, msg.dlc if msg.is_remote_frame else len(data), time.time_ns(), data)
        if self._batch is not None:
            self._batch.append(record)
            return
        self._write(record)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Frames sent inside the block leave in one write when it ends (in order)."""
        if self._batch is not None:
            yield
            return
        self._batch = []
        try:
            yield
        finally:
            records, self._batch = self._batch, None
            if records:
                self._write(b"".join(records))

    # -------------------------------------------------------------- raw-frame fast path
    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Standard-id data frames ``(arbitration_id, data)``, in order, in one write.

        The caller vouches for them (11-bit id, at most 8 bytes: the protocol codec made them);
        no ``can.Message`` is built. Inside :meth:`batch` they join the batch.
        """
        pack = RECORD.pack
        sent_ns = time.time_ns()  # the frames' time on the bus (the hub keeps a sender's stamp)
        records = [pack(can_id, len(data), sent_ns, data) for can_id, data in frames]
        if self._batch is not None:
            self._batch.extend(records)
        elif records:
            self._write(b"".join(records))

    # ------------------------------------------------- records for a compiled cycle
    #: the records as bytes (spray_hil.raw_codec_kernel.HUB_RECORD): size, data offset, stamp offset
    record_layout: tuple[int, int, int] = (RECORD_SIZE, 16, 8)
    record_struct = RECORD

    def recv_records_into(self, buf: memoryview) -> int:
        """The whole records received so far copied into ``buf`` without waiting (drivers/transport.py
        ``SupportsRecords``): their bytes, or −1 while messages taken out by ``recv`` wait (read those
        first, the ordinary way). A record's part, and what does not fit, stay for the next read."""
        if self._queue:
            return -1
        pending = self._pending
        have = len(pending)
        if have > len(buf):
            return -1
        if have:
            buf[:have] = pending
        try:
            got = self._sock.recv_into(buf[have:])
        except BlockingIOError:
            got = -1
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: receive failed: {exc}") from exc
        if got == 0 and len(buf) > have:
            raise can.CanOperationError(f"{self.channel_info}: the hub closed the connection")
        total = have + max(got, 0)
        usable = total - total % RECORD_SIZE
        if have or usable != total:
            self._pending = bytearray(buf[usable:total])
        return usable

    def unread_records(self, data: memoryview) -> None:
        """Records back in front of whatever is still to be read (the next read of any kind sees them first)."""
        self._pending[:0] = data

    def send_records(self, data: memoryview) -> None:
        """Whole records in one write (inside :meth:`batch`, into the batch)."""
        if self._batch is not None:
            self._batch.append(bytes(data))
            return
        self._write(data)  # type: ignore[arg-type]

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        """Every whole frame already received, waiting up to ``timeout`` s for the first.

        Each is ``(id_word, dlc, timestamp_ns, data8)`` (:data:`spray_hil.frames.RawFrame`);
        ``[]`` on a timeout. Raises ``can.CanOperationError`` when the link fails or the hub closes it.
        """
        out: list[RawFrame] = []
        while self._queue:  # frames already turned into messages by recv(): keep the order
            msg = self._queue.popleft()
            flags = (EFF_FLAG if msg.is_extended_id else 0) | (RTR_FLAG if msg.is_remote_frame else 0) | (
                ERR_FLAG if msg.is_error_frame else 0)
            out.append((msg.arbitration_id | flags, msg.dlc, round(msg.timestamp * 1e9), bytes(msg.data).ljust(8, b"\0")))
        if len(self._pending) < RECORD_SIZE:
            if not out and not self._fill(timeout):
                return out
        usable = len(self._pending) - len(self._pending) % RECORD_SIZE
        if usable:
            out.extend(RECORD.iter_unpack(memoryview(self._pending)[:usable]))
            del self._pending[:usable]
        return out

    def _fill(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` for bytes and append them to the pending buffer; False on a timeout.

        The socket is asked first (non-blocking) and waited on only when it has nothing: the
        real-time loop reads answers that arrived while it slept, so the wait would be a system
        call for nothing in nearly every cycle.
        """
        chunk = self._recv_now()
        if chunk is None:
            try:
                ready, _, _ = select.select([self._sock], [], [], timeout)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"{self.channel_info}: receive failed: {exc}") from exc
            if not ready:
                return False
            chunk = self._recv_now()
            if chunk is None:
                return False
        self._pending += chunk
        return True

    def _recv_now(self) -> bytes | None:
        """What the socket holds now (None: nothing yet); raises when the link failed or the hub closed it."""
        try:
            chunk = self._sock.recv(_RECV_BYTES)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: receive failed: {exc}") from exc
        if not chunk:
            raise can.CanOperationError(f"{self.channel_info}: the hub closed the connection")
        return chunk

    def _write(self, payload: bytes) -> None:
        try:
            try:
                sent = self._sock.send(payload)  # a cycle's 72 bytes nearly always go in one call
            except BlockingIOError:
                sent = 0
            if sent == len(payload):
                return
            view = memoryview(payload)[sent:]
            while view:
                try:
                    sent = self._sock.send(view)
                except BlockingIOError:
                    select.select([], [self._sock], [], 1.0)
                    continue
                view = view[sent:]
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._queue:
            return self._queue.popleft(), False
        if len(self._pending) < RECORD_SIZE and not self._fill(timeout):
            return None, False
        usable = len(self._pending) - len(self._pending) % RECORD_SIZE
        if usable == 0:
            return None, False
        channel = self.channel
        for raw_id, dlc, ts, data in RECORD.iter_unpack(memoryview(self._pending)[:usable]):
            remote = bool(raw_id & RTR_FLAG)
            self._queue.append(can.Message(
                timestamp=ts / 1e9, arbitration_id=raw_id & _ID_MASK, is_extended_id=bool(raw_id & EFF_FLAG),
                is_remote_frame=remote, is_error_frame=bool(raw_id & ERR_FLAG), dlc=min(dlc, 8),
                data=None if remote else data[:dlc], channel=channel, check=False,
            ))
        del self._pending[:usable]
        return self._queue.popleft(), False

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        with contextlib.suppress(OSError):
            self._sock.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def link_dead_reason(self) -> str | None:
        """Why the link is known to be dead (a receive timeout and a closed hub look alike)."""
        if self._closed or self._sock.fileno() < 0:
            return "sprayhub connection closed locally"
        try:
            peeked = self._sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            return f"sprayhub connection failed: {exc}"
        return "the hub closed the connection" if peeked == b"" else None
