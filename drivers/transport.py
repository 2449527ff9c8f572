"""Opening python-can buses from a validated config, and CanFrame <-> can.Message.

The config model (:class:`~spray_hil.hil_config.TransportConfig`) is pure and lives in the
core; it is re-exported here for the callers that open a bus.

Only four interfaces are possible: ``socketcan`` (vcan0/can0 on Linux with
CAN support; python-can's bus with the raw-frame path,
:mod:`spray_hil.drivers.socketcan_raw`), ``sprayhub`` (the project's hub over
its binary link, the default), ``socketcand`` (the ASCII-over-TCP protocol; the project's hub or a
real daemon) and ``virtual`` (in-process). UDP multicast cannot be
configured: it would send traffic off the machine.
"""

from __future__ import annotations

import logging
import socket
import time
from contextlib import AbstractContextManager, nullcontext
from collections.abc import Iterable
from typing import Any, Final, Protocol, runtime_checkable

import can

from spray_hil.errors import BusError, ConfigError, FrameError
from spray_hil.frames import CanFrame, RawFrame, bus_arrival_ns
from spray_hil.hil_config import ALLOWED_INTERFACES, TransportConfig

__all__ = [
    "ALLOWED_INTERFACES", "TransportConfig", "frame_to_message", "link_dead_reason", "message_to_frame", "open_bus",
    "socketcan_available",
]


def socketcan_available() -> tuple[bool, str]:
    """``(True, "")`` if this kernel can create AF_CAN raw sockets, else ``(False, why)``."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "this Python/OS has no socket.AF_CAN (SocketCAN is Linux-only)"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"the kernel refuses AF_CAN sockets ({exc}); it was built without CONFIG_CAN"
    sock.close()
    return True, ""


def _wait_for_server(host: str, port: int, timeout_ns: int) -> None:
    """Poll until a TCP server accepts on host:port: python-can's own connect loop spins
    for 10 s and ends in a bare TimeoutError, which names neither host nor cause."""
    deadline = time.monotonic_ns() + timeout_ns
    last: OSError | None = None
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return
        except OSError as exc:
            last = exc
        if time.monotonic_ns() >= deadline:
            raise BusError(
                f"no socketcand server reachable at {host}:{port} within {timeout_ns / 1e9:.1f} s: {last}"
            ) from last
        time.sleep(0.05)


def open_bus(cfg: TransportConfig, can_filters: list[dict[str, Any]] | None = None) -> can.BusABC:
    """Open the configured bus; every failure becomes a :class:`BusError` naming interface and channel.

    ``can_filters`` (python-can's format) are applied where the frames are sorted out: by the
    kernel on SocketCAN, by the hub on ``sprayhub``, by python-can itself on the others.
    """
    if cfg.interface not in ALLOWED_INTERFACES:  # also guards model_construct()ed configs
        raise ConfigError(f"transport.interface {cfg.interface!r} is not one of {ALLOWED_INTERFACES}")
    kwargs: dict[str, Any] = {"receive_own_messages": cfg.receive_own_messages}
    where = f"{cfg.interface} channel {cfg.channel!r}"
    if cfg.interface == "socketcan":
        ok, why = socketcan_available()
        if not ok:
            raise BusError(f"cannot open {where}: SocketCAN unavailable: {why}")
    elif cfg.interface in ("socketcand", "sprayhub"):
        where += f" at {cfg.host}:{cfg.port}"
        _wait_for_server(cfg.host, cfg.port, cfg.connect_timeout_ns)
        kwargs.update(host=cfg.host, port=cfg.port)
        if cfg.interface == "socketcand":
            kwargs["tcp_tune"] = cfg.tcp_tune
        kwargs.pop("receive_own_messages")  # the server decides about echo
    if can_filters:
        kwargs["can_filters"] = can_filters
    try:
        if cfg.interface == "socketcan":
            # python-can's SocketCAN bus with the raw-frame fast path (drivers/socketcan_raw.py);
            # imported here: python-can's SocketCAN module needs Linux
            from spray_hil.drivers.socketcan_raw import SocketcanRawBus

            return SocketcanRawBus(channel=cfg.channel, **kwargs)
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except (can.CanError, OSError, ValueError, TimeoutError) as exc:
        raise BusError(f"cannot open {where}: {exc}") from exc


def frame_to_message(frame: CanFrame) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote_frame,
        is_error_frame=frame.is_error_frame,
        dlc=len(frame.data),
        timestamp=frame.timestamp_ns / 1e9,
    )


def message_to_frame(msg: can.Message, timestamp_ns: int | None = None) -> CanFrame:
    """Convert a received message; ``timestamp_ns`` overrides the bus's float timestamp.

    Raises :class:`FrameError` for anything that is not a classical CAN frame.
    """
    if msg.is_fd:
        raise FrameError(f"CAN FD frame 0x{msg.arbitration_id:X} on a classical CAN protocol")
    data = b"" if msg.is_remote_frame else bytes(msg.data[: msg.dlc])
    ts = timestamp_ns if timestamp_ns is not None else max(0, round(msg.timestamp * 1e9))
    return CanFrame(
        arbitration_id=msg.arbitration_id,
        data=data,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        timestamp_ns=ts,
    )


def clock_pair(attempts: int = 3, window_ns: int = 20_000) -> tuple[int, int]:
    """(monotonic, wall) ns read together: the monotonic reading is the midpoint of two around the wall's.

    Mapping a bus's wall-clock stamp onto the monotonic clock is off by however long passes between
    the two reads: a thread preempted there would misplace a frame by the preemption. Reads until
    the bracket is within ``window_ns`` (at most ``attempts`` times; the narrowest bracket wins).
    """
    best = (0, 0, -1)
    for _ in range(attempts):
        before = time.monotonic_ns()
        wall = time.time_ns()
        after = time.monotonic_ns()
        if best[2] < 0 or after - before < best[2]:
            best = ((before + after) // 2, wall, after - before)
        if after - before <= window_ns:
            break
    return best[0], best[1]


def arrival_ns(stamp_wall_ns: int) -> int:
    """A frame's wall-clock bus stamp as a time on the monotonic clock (the reading now where the stamp is not current)."""
    mono, wall = clock_pair()
    return bus_arrival_ns(stamp_wall_ns, mono, wall)


def link_dead_reason(bus: can.BusABC) -> str | None:
    """Why the link under ``bus`` is known to be dead, or None if alive or unknowable.

    python-can's socketcand client returns None from ``recv`` on a closed TCP
    connection exactly as on a timeout, so the socket is asked directly: a
    non-blocking peek returning b"" means the peer closed it.
    """
    if _has(bus, ReportsLink):
        return bus.link_dead_reason()  # type: ignore[attr-defined, no-any-return]
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    if isinstance(sock, socket.socket):
        if sock.fileno() < 0:
            return "socketcand connection closed locally"
        try:
            peeked = sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            return f"socketcand connection failed: {exc}"
        return "socketcand server closed the connection" if peeked == b"" else None
    if getattr(bus, "_open", True) is False:  # VirtualBus after shutdown
        return "bus was shut down"
    return None


@runtime_checkable
class SupportsBatch(Protocol):
    """A bus that can put several frames into one write (the hub's ``sprayhub`` interface).

    A control cycle's commands and SYNC, or a drive pair's two feedbacks, then cost the
    receiving process one wake-up instead of one per frame.
    """

    def batch(self) -> AbstractContextManager[None]: ...


_NO_BATCH: Final = nullcontext()
# isinstance() against a runtime-checkable Protocol walks the protocol's members every call
# (tens of µs in 3.11); these run on every control cycle, so the answer is kept per class
_CAPABLE: dict[tuple[type, type], bool] = {}


def _has(bus: object, capability: type) -> bool:
    key = (type(bus), capability)
    known = _CAPABLE.get(key)
    if known is None:
        known = _CAPABLE[key] = isinstance(bus, capability)
    return known


def batched(bus: can.BusABC | None) -> AbstractContextManager[None]:
    """``bus.batch()`` where the bus supports it, else a no-op context."""
    if bus is not None and _has(bus, SupportsBatch):
        return bus.batch()  # type: ignore[attr-defined, no-any-return]
    return _NO_BATCH


@runtime_checkable
class ReportsLink(Protocol):
    """A bus that can tell a dead link from a quiet one (the ``sprayhub`` interface)."""

    def link_dead_reason(self) -> str | None: ...


@runtime_checkable
class SupportsRawFrames(Protocol):
    """A bus with a fast path that builds no ``can.Message`` per frame (the ``sprayhub`` interface).

    ``send_raw`` takes standard-id data frames ``(arbitration_id, data)`` the caller's codec
    made, all in one write; ``recv_raw`` returns every frame already received as
    :data:`~spray_hil.frames.RawFrame` tuples, waiting up to ``timeout`` s for the first.
    On a per-cycle path each ``can.Message`` and its conversion cost microseconds that a small
    ARM computer does not have; the frames and their order are the same either way.
    """

    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None: ...

    def recv_raw(self, timeout: float | None) -> list[RawFrame]: ...


def supports_raw(bus: can.BusABC | None) -> bool:
    """Whether ``bus`` offers the raw-frame fast path (answer kept per class)."""
    return bus is not None and _has(bus, SupportsRawFrames)


@runtime_checkable
class SupportsRecords(Protocol):
    """A raw-frame bus whose frames are fixed-size records a compiled cycle reads and writes as bytes
    (:data:`~spray_hil.raw_codec_kernel.HUB_RECORD`: the ``sprayhub`` interface's own records, and
    SocketCAN's raw path, which writes its frames and their kernel stamps in that layout).

    ``record_layout`` is ``(size, data offset, stamp offset or -1)`` and ``record_struct`` a
    :class:`struct.Struct` that unpacks a record into a :data:`~spray_hil.frames.RawFrame`.
    ``recv_records_into(buf)`` copies the whole records received so far into ``buf`` without
    waiting and returns their bytes (−1: frames already taken out as messages wait first: read
    them the ordinary way); ``unread_records(data)`` puts records back in front, for the next
    read of any kind; ``send_records(data)`` writes records in one call.
    """

    record_layout: tuple[int, int, int]
    record_struct: Any

    def recv_records_into(self, buf: memoryview) -> int: ...

    def unread_records(self, data: memoryview) -> None: ...

    def send_records(self, data: memoryview) -> None: ...


def supports_records(bus: can.BusABC | None) -> bool:
    """Whether ``bus`` offers :class:`SupportsRecords` (answer kept per class)."""
    return bus is not None and _has(bus, SupportsRecords)


@runtime_checkable
class SupportsBoundedRead(Protocol):
    """A raw-frame bus that reads one frame per system call (SocketCAN) and can stop early.

    ``recv_raw_upto(timeout, max_frames)`` is ``recv_raw`` that returns after ``max_frames`` frames,
    leaving the rest queued: a driver that waits for two answers then makes two reads, not a third
    that finds the socket empty. A bus that reads everything queued in one call (the hub's link)
    has nothing to gain and does not offer it.
    """

    def recv_raw_upto(self, timeout: float | None, max_frames: int) -> list[RawFrame]: ...


def supports_bounded_read(bus: can.BusABC | None) -> bool:
    """Whether ``bus`` offers :class:`SupportsBoundedRead` (answer kept per class)."""
    return bus is not None and _has(bus, SupportsBoundedRead)


def quiet_socketcand_logger() -> None:
    """Silence python-can's socketcand client below errors: the stock client warns on every
    partial TCP read while a backlog drains (a sniffer's stream, a reconnect)."""
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
