"""One client connection of the hub: its protocol state and the dispatch of its commands.

States: ``nobus`` (connected, greeted with ``< hi >``) -> ``< open NAME >`` -> ``bcm`` ->
``< rawmode >`` -> ``raw`` (receives frames) and back with ``< bcmmode >``; ``closed`` at the
end.  ``open`` names a bus allowed by the hub (``< error could not open bus >`` and close
otherwise, as socketcand does); ``send``/``sendrtr`` work in BCM and raw mode, malformed
ones are counted in ``bad_lines`` and ignored (python-can's client raises on any
``< error ... >`` it cannot parse); BCM jobs are not implemented; ``< echo >`` is echoed,
``< stats >`` (any state) answers the hub's stats; anything else gets
``< error unknown command >``.  ``< sprayhub-binary >`` (after ``open``) answers ``< ok >``
and switches the connection, both ways, to fixed-size binary records
(:mod:`~spray_hil.virtual_bus.fastlink`, the ``sprayhub`` python-can interface): the session
then receives frames like a raw-mode one, with no handshake hold (that client reads the
``< ok >`` exactly), and a record the bus cannot carry is counted in ``bad_lines``.
``< sprayhub-filter WORD:MASK ... >`` (after ``open``, before the binary switch; hex, the id word
with the SocketCAN flags as in a record) sets the session's acceptance filters, as
``CAN_RAW_FILTER`` does on a raw CAN socket: a frame reaches the session only if
``word & mask == frame_word & mask`` for one of them (none: every frame; error frames always).
A flood on an id nobody filters for then costs the other clients nothing.  On a bus
with neither wire emulation nor bus faults (:attr:`Channel.direct`) well-formed records skip the
frame objects: checked with integer tests, counted, re-stamped and handed to each binary
receiver as one batch that it writes at once (:meth:`Channel.forward_records`); ASCII receivers
still get one line per frame, coalesced into one write per loop iteration.

Input framing is :func:`~spray_hil.virtual_bus.codec.extract_messages`: garbage and over-long
input is counted and discarded.  Output to the client is a bounded queue (``queue_frames``)
behind a fixed kernel send buffer and 64 KiB in the transport: while the socket does not
drain, new frames are dropped and counted in ``queue_drops``.  A slow reader is not
disconnected and never stalls the bus.  Frames are held for ``handshake_grace_s`` after the
rawmode ``< ok >`` (released early when the client sends anything or its queue fills): the
stock python-can client reads that ``< ok >`` with one ``recv`` and fails if a frame arrives
in the same read.  A client that never opens a bus is closed after ``handshake_timeout_s``.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections import deque
from typing import Any, Protocol

from pydantic import Field

from spray_hil.config import Frozen
from spray_hil.errors import FrameError
from spray_hil.virtual_bus import codec, fastlink
from spray_hil.virtual_bus.channel import Channel
from spray_hil.virtual_bus.frame_bits import fast_record

__all__ = ["CLIENT_KEYS", "ClientSession", "SessionHost", "SessionLimits"]

log = logging.getLogger(__name__)

CLIENT_KEYS = ("frames_in", "frames_out", "error_frames_out", "data_bytes_in", "data_bytes_out",
               "tcp_bytes_in", "tcp_bytes_out", "bad_lines", "garbage_bytes", "queue_drops",
               "replies_dropped")
_TRANSPORT_HIGH_WATER = 64 * 1024


class SessionLimits(Frozen):
    """Per-connection bounds (the hub validates them and names the offending setting)."""

    queue_frames: int = Field(4096, ge=1)
    max_message_chars: int = Field(256, ge=64)
    handshake_grace_s: float = Field(0.2, ge=0)
    handshake_timeout_s: float | None = Field(30.0, ge=1e-3)
    socket_sndbuf_bytes: int | None = Field(128 * 1024, ge=4096)


class SessionHost(Protocol):
    """What a session needs from the hub that accepted it."""

    def admit(self, session: ClientSession) -> bool: ...

    def forget(self, session: ClientSession) -> None: ...

    def open_channel(self, name: str) -> Channel | None: ...

    def stats_snapshot(self) -> dict[str, Any]: ...

    def note(self, event: str) -> None: ...


_RECV_BYTES = 256 * 1024  # asyncio's own read size: a flood is read in the same chunks as before
_TEXT_FRAME_BYTES = 48  # a socketcand "< send 123 8 … >" line of eight data bytes, and some


class ClientSession(asyncio.BufferedProtocol):
    """One socketcand connection; runs on the hub's event loop only.

    Buffered: the transport reads into one buffer per session (``recv_into``) instead of
    allocating a fresh 256 KiB ``bytes`` for every read, which a control cycle pays twice.
    """

    def __init__(self, host: SessionHost, cid: int, limits: SessionLimits) -> None:
        self.host, self.id, self.limits = host, cid, limits
        self.transport: asyncio.Transport | None = None
        self.peer, self.state = "?", "nobus"
        self.channel: Channel | None = None
        self.inbuf = bytearray()
        self.rxbuf = bytearray(_RECV_BYTES)
        self.rxview = memoryview(self.rxbuf)
        self.out: deque[bytes] = deque()
        self.write_paused = self.held = self.flush_scheduled = self.reading_paused = False
        self.binary = False
        self.filters: tuple[tuple[int, int], ...] = ()  # (id word, mask); none: every frame
        self.c = dict.fromkeys(CLIENT_KEYS, 0)

    # -- asyncio.Protocol -----------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        peer = transport.get_extra_info("peername")
        # a client of the local socket has no address of its own (virtual_bus/local_link.py)
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else (str(peer) or "local socket")
        transport.set_write_buffer_limits(high=_TRANSPORT_HIGH_WATER)
        sock = transport.get_extra_info("socket")
        if sock is not None and self.limits.socket_sndbuf_bytes is not None:
            # A fixed kernel buffer (no autotuning to megabytes) bounds how stale a slow reader gets.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.limits.socket_sndbuf_bytes)
        if not self.host.admit(self):
            self.state = "closed"
            transport.write(codec.ERROR_TOO_MANY_CLIENTS)
            transport.close()
            return
        transport.write(codec.HI)
        self.c["tcp_bytes_out"] += len(codec.HI)
        if self.limits.handshake_timeout_s is not None:
            asyncio.get_running_loop().call_later(self.limits.handshake_timeout_s, self._handshake_deadline)

    def connection_lost(self, exc: Exception | None) -> None:
        was_open = self.state != "closed"
        self.state = "closed"
        if self.channel is not None:
            self.channel.leave(self)
        if was_open:
            self.host.forget(self)

    def get_buffer(self, sizehint: int) -> memoryview:
        channel = self.channel
        if channel is not None and channel.limits.emulate_bitrate:
            # A CAN controller's transmit queue holds a few dozen frames; the rest waits in the
            # sender's socket. One read of a flood's backlog (256 KiB: 16 384 records) would put all
            # of it in the queue in one callback — tens of milliseconds in which no other client's
            # frame is read and no wire timer runs — before the pause below could take effect.
            per_frame = fastlink.RECORD_SIZE if self.binary else _TEXT_FRAME_BYTES
            return self.rxview[:channel.limits.tx_queue_frames * per_frame]
        return self.rxview

    def buffer_updated(self, nbytes: int) -> None:
        self.c["tcp_bytes_in"] += nbytes
        if self.binary and not self.inbuf and not nbytes % fastlink.RECORD_SIZE:
            # whole records and nothing left from before (a control cycle's write): straight from the read buffer
            self._route_records(list(fastlink.RECORD.iter_unpack(self.rxview[:nbytes])))
            return
        self.inbuf += self.rxview[:nbytes]
        if self.binary:
            self._records_received()
            return
        msgs, bad, garbage = codec.extract_messages(self.inbuf, self.limits.max_message_chars)
        self.c["bad_lines"] += bad
        self.c["garbage_bytes"] += garbage
        for msg in msgs:
            if self.state == "closed":
                break
            try:
                self.handle(msg)
            except Exception:  # a hub bug must cost one message, not the connection
                log.exception("client %d (%s): failed to handle %r", self.id, self.peer, msg)
                self.c["bad_lines"] += 1

    def pause_writing(self) -> None:
        self.write_paused = True

    def resume_writing(self) -> None:
        self.write_paused = False
        self.flush()

    # -- command dispatch -------------------------------------------------------------
    def handle(self, msg: bytes) -> None:
        """Act on one complete ``<...>`` message from the client."""
        words = codec.message_words(msg)
        if not words:
            self.c["bad_lines"] += 1
            return
        if self.held:  # it talks, so it has read the rawmode "< ok >"
            self.release()
        cmd, args = words[0], words[1:]
        if cmd == "echo" and not args:
            self.reply(codec.ECHO)
        elif cmd == "stats" and not args:
            self.reply(codec.format_stats(self.host.stats_snapshot()))
        elif self.state == "nobus" and cmd == "open" and len(args) == 1:
            self._open(args[0])
        elif self.state != "nobus" and cmd in ("send", "sendrtr"):
            self._send(cmd, args, msg)
        elif self.state != "nobus" and cmd in ("rawmode", "bcmmode") and not args:
            self._mode(cmd)
        elif self.state != "nobus" and cmd == "sprayhub-binary" and not args:
            self._binary()
        elif self.state != "nobus" and cmd == "sprayhub-filter":
            self._filter(args)
        else:
            self.c["bad_lines"] += 1
            self.reply(codec.ERROR_UNKNOWN_COMMAND)

    def _open(self, name: str) -> None:
        channel = self.host.open_channel(name)
        if channel is None:
            self.reply(codec.ERROR_COULD_NOT_OPEN)
            assert self.transport is not None
            self.transport.close()
            return
        self.channel, self.state = channel, "bcm"
        self.reply(codec.OK)

    def _send(self, cmd: str, args: list[str], msg: bytes) -> None:
        try:
            frame, dlc = codec.parse_send(cmd, args)
        except ValueError as exc:
            self.c["bad_lines"] += 1
            log.debug("client %d (%s): ignored %r: %s", self.id, self.peer, msg, exc)
            return
        assert self.channel is not None
        self.c["frames_in"] += 1
        self.c["data_bytes_in"] += len(frame.data)
        self.channel.transmit(frame, dlc, self)

    def _mode(self, cmd: str) -> None:
        assert self.channel is not None
        self.reply(codec.OK)
        if cmd == "rawmode" and self.state != "raw":
            self.state = "raw"
            self.channel.join(self)
            self.held = self.limits.handshake_grace_s > 0
            if self.held:
                asyncio.get_running_loop().call_later(self.limits.handshake_grace_s, self.release)
        elif cmd == "bcmmode":
            self.state = "bcm"
            self.channel.leave(self)

    def _filter(self, args: list[str]) -> None:
        """``< sprayhub-filter WORD:MASK ... >``: receive only frames whose id word matches one filter."""
        try:
            filters = tuple(codec.parse_filter(arg) for arg in args)
        except ValueError as exc:
            self.c["bad_lines"] += 1
            log.debug("client %d (%s): ignored a filter: %s", self.id, self.peer, exc)
            self.reply(codec.ERROR_UNKNOWN_COMMAND)
            return
        self.filters = filters
        self.reply(codec.OK)

    def _binary(self) -> None:
        assert self.channel is not None
        self.reply(codec.OK)
        self.binary, self.held = True, False
        if self.state != "raw":
            self.state = "raw"
            self.channel.join(self)
        # bytes after the command in the same segment are already records
        self._records_received()

    def _records_received(self) -> None:
        records, used = fastlink.split_records(self.inbuf)
        if not used:
            return
        del self.inbuf[:used]
        self._route_records(records)

    def _route_records(self, records: list[tuple[int, int, int, bytes]]) -> None:
        channel = self.channel
        assert channel is not None
        channel.hold_nodes()  # in-process nodes (attached drives) take their frames once all are routed
        try:
            if channel.direct and self.state != "closed":
                self._forward(channel, records)
                return
            channel.begin_batch()  # what reaches the bus now (faults without emulation) leaves in one write
            try:
                self._transmit_records(channel, records)
            finally:
                channel.end_batch()
        finally:
            channel.release_nodes()

    def _forward(self, channel: Channel, records: list[tuple[int, int, int, bytes]]) -> None:
        """The fast path: runs of well-formed records go to the bus as they are, the others one by one."""
        start = 0
        for i, (raw_id, dlc, _ts, _data) in enumerate(records):
            if not fast_record(raw_id, dlc):
                if i > start:
                    self._forward_run(channel, records[start:i])
                self._transmit_records(channel, records[i:i + 1])
                start = i + 1
        if start < len(records):
            self._forward_run(channel, records[start:] if start else records)

    def _forward_run(self, channel: Channel, run: list[tuple[int, int, int, bytes]]) -> None:
        self.c["frames_in"] += len(run)
        self.c["data_bytes_in"] += channel.forward_records(run, self)

    def _transmit_records(self, channel: Channel, records: list[tuple[int, int, int, bytes]]) -> None:
        for raw_id, dlc, ts, data in records:
            if self.state == "closed":
                break
            try:  # the client's send stamp rides along: the emulated wire starts the frame then
                frame = fastlink.frame_of(raw_id, dlc, max(ts, 0), data[:dlc])
            except FrameError as exc:
                self.c["bad_lines"] += 1
                log.debug("client %d (%s): ignored a record: %s", self.id, self.peer, exc)
                continue
            self.c["frames_in"] += 1
            self.c["data_bytes_in"] += len(frame.data)
            channel.transmit(frame, dlc, self)

    def _handshake_deadline(self) -> None:
        if self.state == "nobus" and self.transport is not None:
            self.host.note("handshake_timeouts")
            self.transport.close()

    # -- the channel's Receiver -------------------------------------------------------
    def enqueue(self, line: bytes, data_len: int, error: bool = False) -> bool:
        if self.held and len(self.out) >= self.limits.queue_frames:
            # A full queue means the rawmode "< ok >" is long read; the hold must not lose frames.
            self.release()
        if len(self.out) >= self.limits.queue_frames:
            self.c["queue_drops"] += 1
            return False
        self.out.append(line)
        self.c["error_frames_out" if error else "frames_out"] += 1
        self.c["data_bytes_out"] += data_len
        if not (self.flush_scheduled or self.write_paused or self.held):
            # Coalesce all frames routed in this loop iteration into one write.
            self.flush_scheduled = True
            asyncio.get_running_loop().call_soon(self.flush)
        return True

    def enqueue_records(self, records: list[bytes], data_lens: list[int]) -> int:
        """Records routed from one read, written now (nothing else of that read is left to coalesce)."""
        if self.held or len(self.out) + len(records) > self.limits.queue_frames:
            return sum(self.enqueue(r, n) for r, n in zip(records, data_lens))  # the bounds, frame by frame
        self.out.extend(records)
        self.c["frames_out"] += len(records)
        self.c["data_bytes_out"] += sum(data_lens)
        self.flush()
        return len(records)

    def pause_reading(self) -> None:
        if self.transport is not None and self.state != "closed" and not self.reading_paused:
            self.reading_paused = True
            self.transport.pause_reading()

    def resume_reading(self) -> None:
        if self.reading_paused:
            self.reading_paused = False
            if self.transport is not None and self.state != "closed":
                self.transport.resume_reading()

    # -- output -------------------------------------------------------------------------
    def flush(self) -> None:
        self.flush_scheduled = False
        if self.write_paused or self.held or self.transport is None or self.state == "closed":
            return
        if self.out:
            data = b"".join(self.out)
            self.out.clear()
            self.c["tcp_bytes_out"] += len(data)
            self.transport.write(data)

    def release(self) -> None:
        self.held = False
        self.flush()

    def reply(self, line: bytes) -> None:
        if self.transport is None or self.state == "closed":
            return
        if self.write_paused:  # a client that does not read gets no unbounded reply backlog
            self.c["replies_dropped"] += 1
            return
        self.flush()
        self.c["tcp_bytes_out"] += len(line)
        self.transport.write(line)

    def close(self) -> None:
        """Flush what is queued and close the connection (the hub's stop)."""
        self.held = False
        self.flush()
        if self.transport is not None:
            self.transport.close()

    def snapshot(self) -> dict[str, Any]:
        return {"id": self.id, "peer": self.peer, "state": self.state,
                "channel": self.channel.name if self.channel else None,
                "connected": self.state != "closed", "queue_depth": len(self.out), **self.c}
