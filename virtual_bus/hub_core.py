"""Internals of the socketcand hub (:mod:`spray_hil.virtual_bus.hub`): the classical-CAN frame codec of the
socketcand ASCII protocol, ``<...>`` message framing, one connection per client and one
:class:`HubChannel` per bus (routing, optional wire emulation, the fault pipeline).  Pure
helpers (:func:`frame_bits`, :func:`parse_frame_command`, :func:`format_frame`,
:func:`extract_messages`) have no I/O; the classes run on the hub's event loop only.
"""

from __future__ import annotations

import asyncio
import logging
import re
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from spray_hil.virtual_bus.faults import ERROR_CLASSES, FaultInjector

if TYPE_CHECKING:
    from spray_hil.virtual_bus.hub import SocketcandHub

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
CHANNEL_RE = re.compile(r"[A-Za-z0-9_.-]{1,16}\Z")
_HEX = frozenset("0123456789abcdefABCDEF")
_WS = b" \t\r\n"
CLIENT_KEYS = ("frames_in", "frames_out", "error_frames_out", "data_bytes_in", "data_bytes_out",
                "tcp_bytes_in", "tcp_bytes_out", "bad_lines", "garbage_bytes", "queue_drops",
                "replies_dropped")
CHANNEL_KEYS = ("frames_in", "frames_routed", "frames_out", "error_frames_out", "bus_bits")
FAULT_KEYS = ("dropped", "duplicated", "delayed", "reordered", "error_frames",
               "bus_off_suppressed", "bus_off_episodes")


def frame_bits(data_len: int, extended: bool) -> int:
    """Worst-case bits a classical CAN frame occupies, bit stuffing and 3-bit IFS included.

    ``g + 8n + 13 + floor((g + 8n - 1) / 4)`` with g = 34 (11-bit id) or 54 (29-bit id) and
    n data bytes (Davis et al., 2007): 55..135 bits standard, 80..160 extended.
    """
    if not 0 <= data_len <= 8:
        raise ValueError(f"classical CAN carries 0..8 data bytes, got {data_len}")
    g = 54 if extended else 34
    return g + 8 * data_len + 13 + (g + 8 * data_len - 1) // 4


@dataclass(frozen=True, slots=True)
class CanFrame:
    can_id: int
    extended: bool
    data: bytes = b""
    remote: bool = False
    dlc: int = 0

    @property
    def bits(self) -> int:
        return frame_bits(0 if self.remote else len(self.data), self.extended)

    @property
    def arbitration_key(self) -> tuple[int, int, int]:
        # Base id first; at equal base id a standard frame wins (SRR/IDE are recessive).
        if self.extended:
            return (self.can_id >> 18, 1, self.can_id & 0x3FFFF)
        return (self.can_id, 0, 0)


def parse_frame_command(cmd: str, args: list[str]) -> CanFrame:
    """Parse the arguments of ``send``/``sendrtr``; ValueError says what is wrong."""
    if len(args) < 2:
        raise ValueError(f"expected '< {cmd} ID DLC ... >'")
    ident, dlc_tok, data = args[0], args[1], args[2:]
    if not 1 <= len(ident) <= 8 or not _HEX.issuperset(ident):
        raise ValueError(f"bad CAN id {ident!r}")
    can_id, extended = int(ident, 16), len(ident) == 8
    if extended and can_id > 0x1FFFFFFF:
        raise ValueError(f"extended id 0x{can_id:X} exceeds 29 bits")
    if not extended and can_id > 0x7FF:
        raise ValueError(f"standard id 0x{can_id:X} exceeds 11 bits (use 8 digits for extended)")
    if not (dlc_tok.isascii() and dlc_tok.isdigit()) or int(dlc_tok) > 8:
        raise ValueError(f"bad DLC {dlc_tok!r}, expected 0..8")
    dlc = int(dlc_tok)
    if cmd == "sendrtr":
        if data:
            raise ValueError("sendrtr takes no data bytes")
        return CanFrame(can_id, extended, b"", remote=True, dlc=dlc)
    if len(data) != dlc:
        raise ValueError(f"DLC {dlc} but {len(data)} data bytes")
    if any(not 1 <= len(tok) <= 2 or not _HEX.issuperset(tok) for tok in data):
        raise ValueError(f"bad data bytes {data!r}")
    return CanFrame(can_id, extended, bytes(int(tok, 16) for tok in data), dlc=dlc)


def _stamp(t_ns: int) -> str:
    secs, rem = divmod(t_ns, NS_PER_S)
    return f"{secs}.{rem // 1000:06d}"


def format_frame(frame: CanFrame, t_ns: int) -> bytes:
    ident = f"{frame.can_id:08X}" if frame.extended else f"{frame.can_id:03X}"
    if frame.remote:
        return f"< rtr {ident} {_stamp(t_ns)} {frame.dlc} >".encode()
    # No data still needs the separator: python-can splits on it and needs three fields.
    return f"< frame {ident} {_stamp(t_ns)} {frame.data.hex().upper()} >".encode()


def format_error(error_class: int, t_ns: int) -> bytes:
    return f"< error {error_class:03X} {_stamp(t_ns)} >".encode()


def extract_messages(buf: bytearray, max_len: int) -> tuple[list[bytes], int, int]:
    """Remove complete ``<...>`` messages from ``buf``; return (messages, bad, garbage bytes)."""
    msgs: list[bytes] = []
    bad = garbage = pos = 0
    n = len(buf)
    while pos < n:
        start = buf.find(b"<", pos)
        if start < 0:
            garbage += len(buf[pos:].translate(None, _WS))
            pos = n
            break
        garbage += len(buf[pos:start].translate(None, _WS))
        end = buf.find(b">", start + 1)
        restart = buf.find(b"<", start + 1, end if end >= 0 else n)
        if restart >= 0:  # a new message began before this one ended
            bad, pos = bad + 1, restart
            continue
        if end < 0:
            if n - start > max_len:
                bad, pos = bad + 1, n
            else:
                pos = start  # wait for the rest
            break
        if end + 1 - start > max_len:
            bad += 1
        else:
            msgs.append(bytes(buf[start:end + 1]))
        pos = end + 1
    del buf[:pos]
    return msgs, bad, garbage


class HubClient(asyncio.Protocol):
    def __init__(self, hub: SocketcandHub, cid: int) -> None:
        self.hub, self.id = hub, cid
        self.transport: asyncio.Transport | None = None
        self.peer, self.state = "?", "nobus"
        self.channel: HubChannel | None = None
        self.inbuf = bytearray()
        self.out: deque[bytes] = deque()
        self.write_paused = self.held = self.flush_scheduled = self.reading_paused = False
        self.c = dict.fromkeys(CLIENT_KEYS, 0)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        transport.set_write_buffer_limits(high=64 * 1024)
        sock = transport.get_extra_info("socket")
        if sock is not None and self.hub.socket_sndbuf_bytes is not None:
            # A fixed kernel buffer (no autotuning to megabytes) bounds how stale a slow reader gets.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.hub.socket_sndbuf_bytes)
        self.hub._on_connect(self)

    def connection_lost(self, exc: Exception | None) -> None:
        self.state = "closed"
        self.hub._on_disconnect(self)

    def data_received(self, data: bytes) -> None:
        self.c["tcp_bytes_in"] += len(data)
        self.inbuf += data
        msgs, bad, garbage = extract_messages(self.inbuf, self.hub.max_message_chars)
        self.c["bad_lines"] += bad
        self.c["garbage_bytes"] += garbage
        for msg in msgs:
            if self.state == "closed":
                break
            try:
                self.hub._handle(self, msg)
            except Exception:  # a hub bug must cost one message, not the connection
                log.exception("client %d (%s): failed to handle %r", self.id, self.peer, msg)
                self.c["bad_lines"] += 1

    def pause_writing(self) -> None:
        self.write_paused = True

    def resume_writing(self) -> None:
        self.write_paused = False
        self.flush()

    def enqueue(self, line: bytes, data_len: int, error: bool = False) -> None:
        if self.held and len(self.out) >= self.hub.client_queue_frames:
            # A full queue means the rawmode "< ok >" is long read; the hold must not lose frames.
            self.release()
        if len(self.out) >= self.hub.client_queue_frames:
            self.c["queue_drops"] += 1
            return
        self.out.append(line)
        key = "error_frames_out" if error else "frames_out"
        self.c[key] += 1
        self.c["data_bytes_out"] += data_len
        if self.channel is not None:
            self.channel.c[key] += 1
        if not (self.flush_scheduled or self.write_paused or self.held):
            # Coalesce all frames routed in this loop iteration into one write.
            self.flush_scheduled = True
            self.hub._loop().call_soon(self.flush)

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

    def snapshot(self) -> dict[str, Any]:
        return {"id": self.id, "peer": self.peer, "state": self.state,
                "channel": self.channel.name if self.channel else None,
                "connected": self.state != "closed", "queue_depth": len(self.out), **self.c}


class HubChannel:
    """One bus: its raw-mode clients, optional wire emulation and its fault pipeline."""

    def __init__(self, hub: SocketcandHub, name: str) -> None:
        self.hub, self.name = hub, name
        self.raw: dict[HubClient, None] = {}  # insertion-ordered set
        self.c = dict.fromkeys(CHANNEL_KEYS, 0)
        self.faults = dict.fromkeys(FAULT_KEYS, 0)
        script = hub.faults
        self.inj = FaultInjector(script, name) if script is not None and script.has_bus_faults else None
        self.delayed: deque[tuple[int, CanFrame, HubClient]] = deque()
        self.last_due_ns = 0
        self.held: list[list[Any]] = []  # [frames still to pass, deadline_ns, frame, sender]
        self.pending: dict[HubClient, deque[tuple[float, CanFrame]]] = {}
        self.backlog = 0
        self.wake = asyncio.Event()
        self.wire_task = asyncio.ensure_future(self._wire()) if hub.emulate_bitrate else None
        if self.inj is not None:
            self._schedule_fault_timers(self.inj)

    # -- transmission -------------------------------------------------------------
    def transmit(self, frame: CanFrame, sender: HubClient) -> None:
        if self.wire_task is None:
            self.on_bus(frame, sender)
            return
        queue = self.pending.setdefault(sender, deque())
        queue.append((self.hub._loop().time(), frame))
        self.backlog += 1
        if len(queue) >= self.hub.tx_queue_frames and sender.transport and not sender.reading_paused:
            sender.reading_paused = True
            sender.transport.pause_reading()
        self.wake.set()

    async def _wire(self) -> None:
        loop, bitrate = self.hub._loop(), self.hub.bitrate_bps
        bus_free_at = 0.0
        while True:
            if not self.backlog:
                self.wake.clear()
                await self.wake.wait()
                continue
            start = max(bus_free_at, min(q[0][0] for q in self.pending.values() if q))
            sender = min((c for c, q in self.pending.items() if q and q[0][0] <= start),
                         key=lambda c: self.pending[c][0][1].arbitration_key)
            queue = self.pending[sender]
            frame = queue.popleft()[1]
            self.backlog -= 1
            if not queue:
                del self.pending[sender]
            bus_free_at = start + frame.bits / bitrate
            # Sleep granularity is the loop's (~1 ms); the bus clock keeps the average rate exact.
            await asyncio.sleep(max(0.0, bus_free_at - loop.time()))
            if sender.reading_paused and len(queue) <= self.hub.tx_queue_frames // 2:
                sender.reading_paused = False
                if sender.transport is not None and sender.state != "closed":
                    sender.transport.resume_reading()
            self.on_bus(frame, sender)

    def on_bus(self, frame: CanFrame, sender: HubClient) -> None:
        inj = self.inj
        if inj is None:
            self.c["bus_bits"] += frame.bits
            self.fanout(frame, sender)
            return
        t_ns = self.hub.elapsed_ns()
        if inj.in_bus_off(t_ns):
            self.faults["bus_off_suppressed"] += 1
            return
        self.c["bus_bits"] += frame.bits  # a corrupted (dropped) frame used the wire too
        fate = inj.fate(frame.can_id, frame.extended, t_ns)
        if fate.dropped:
            self.faults["dropped"] += 1
            return
        self.faults["duplicated"] += fate.duplicated
        for delay_ns in fate.delays_ns:
            self.faults["delayed"] += delay_ns > 0
            due_ns = max(t_ns + delay_ns, self.last_due_ns)  # delivery stays FIFO
            if due_ns <= t_ns and not self.delayed:
                self.fanout(frame, sender)
                continue
            self.last_due_ns = due_ns
            self.delayed.append((due_ns, frame, sender))
            if len(self.delayed) == 1:
                self._call_at_ns(due_ns, self._release_delayed)

    def _release_delayed(self) -> None:
        now = self.hub.elapsed_ns()
        while self.delayed and self.delayed[0][0] <= now:
            _, frame, sender = self.delayed.popleft()
            self.fanout(frame, sender)
        if self.delayed:
            self._call_at_ns(self.delayed[0][0], self._release_delayed)

    def fanout(self, frame: CanFrame, sender: HubClient | None) -> None:
        if self.inj is not None and self.inj.reorder_rules:
            now = self.hub.elapsed_ns()
            hold = self.inj.reorder(frame.can_id, frame.extended, now)
            if hold is not None:
                self.faults["reordered"] += 1
                self.held.append([hold[0], now + hold[1], frame, sender])
                self._call_at_ns(now + hold[1], self._release_held)
                return
            self.emit(frame, sender)
            for entry in self.held:
                entry[0] -= 1
            self._release_held()
            return
        self.emit(frame, sender)

    def _release_held(self) -> None:
        now = self.hub.elapsed_ns()
        due = [h for h in self.held if h[0] <= 0 or h[1] <= now]
        self.held = [h for h in self.held if not (h[0] <= 0 or h[1] <= now)]
        for _, _, frame, sender in due:
            self.emit(frame, sender)

    def emit(self, frame: CanFrame, sender: HubClient | None) -> None:
        self.c["frames_routed"] += 1
        line, n = format_frame(frame, time.time_ns()), len(frame.data)
        for client in self.raw:
            if client is not sender:
                client.enqueue(line, n)

    def broadcast_error(self, error_class: int) -> None:
        line = format_error(error_class, time.time_ns())
        for client in self.raw:
            client.enqueue(line, 0, error=True)

    # -- fault timers -------------------------------------------------------------
    def _call_at_ns(self, t_ns: int, callback: Callable[..., None], *args: Any) -> None:
        self.hub._loop().call_at((self.hub._start_ns + t_ns) / NS_PER_S, callback, *args)

    def _schedule_fault_timers(self, inj: FaultInjector) -> None:
        now = self.hub.elapsed_ns()
        for ep in inj.bus_off_episodes:
            if ep.stop_ns > now:
                self._call_at_ns(max(now, ep.start_ns), self._bus_off_tick, ep, True)
        for rule in inj.error_frames:
            first = inj.next_error_frame_ns(rule, now)
            if first is not None:
                self._call_at_ns(first, self._error_tick, rule)

    def _bus_off_tick(self, ep: Any, first: bool) -> None:
        now = self.hub.elapsed_ns()
        if now >= ep.stop_ns:
            self.broadcast_error(ERROR_CLASSES["restarted"])
            return
        self.faults["bus_off_episodes"] += first
        self.broadcast_error(ERROR_CLASSES["bus_off"])
        nxt = min(now + round(ep.error_interval_s * NS_PER_S), ep.stop_ns)
        self._call_at_ns(nxt, self._bus_off_tick, ep, False)

    def _error_tick(self, rule: Any) -> None:
        self.faults["error_frames"] += 1
        self.broadcast_error(ERROR_CLASSES[rule.error_class])
        assert self.inj is not None
        nxt = self.inj.next_error_frame_ns(rule, self.hub.elapsed_ns())
        if nxt is not None:
            self._call_at_ns(nxt, self._error_tick, rule)

    def snapshot(self, uptime_s: float) -> dict[str, Any]:
        load = self.c["bus_bits"] / (self.hub.bitrate_bps * uptime_s) if uptime_s > 0 else 0.0
        return {"clients": len(self.raw), **self.c, "bus_load": load,
                "wire_backlog": self.backlog, "faults": dict(self.faults)}
