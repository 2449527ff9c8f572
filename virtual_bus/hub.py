"""The socketcand-protocol CAN hub: listens on TCP (127.0.0.1 by default), accepts clients,
stops cleanly, and keeps the statistics.

Every process gets a real python-can bus with stock python-can code::

    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")

The pieces, one responsibility each: the ASCII protocol in :mod:`~spray_hil.virtual_bus.codec`
(and where python-can's stock client drops remote frames), one connection and its commands in
:mod:`~spray_hil.virtual_bus.session`, one bus (routing, bit-rate emulation with arbitration,
faults) in :mod:`~spray_hil.virtual_bus.channel`, the command line in
:mod:`~spray_hil.virtual_bus.cli`, and helpers to talk to a running hub in
:mod:`~spray_hil.virtual_bus.client`.  Beyond ``max_clients`` connections get
``< error too many clients >``.

Stats (:meth:`SocketcandHub.stats`, ``< stats >``, ``--stats-file``/``--stats-json``) keys:
``schema, host, port, uptime_s, bitrate_bps, emulate_bitrate, fault_seed, totals, channels,
clients``; ``totals``/each ``clients[]`` entry: ``frames_in frames_out error_frames_out
data_bytes_in data_bytes_out tcp_bytes_in tcp_bytes_out bad_lines garbage_bytes queue_drops
replies_dropped`` (clients also ``id peer channel state connected queue_depth``; totals also
``connections clients_active clients_rejected handshake_timeouts frames_routed bus_bits``);
``channels[NAME]``: ``clients frames_in frames_routed frames_out error_frames_out bus_bits
bus_load wire_backlog faults{dropped duplicated delayed reordered error_frames
bus_off_suppressed bus_off_episodes}``.  ``frames_routed`` counts frames put on a bus
(duplicates twice, dropped ones not); ``frames_out`` counts frames queued to clients.
"""

from __future__ import annotations

import asyncio
import contextlib
import concurrent.futures
import json
import logging
import os
import select
import selectors
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine, Iterable
from pathlib import Path
from typing import Any, Self, TypeVar

from spray_hil.errors import BusError, ConfigError, TimeoutError_
from spray_hil.virtual_bus.attached import AttachedNode, LocalPort
from spray_hil.virtual_bus.channel import Channel, ChannelLimits
from spray_hil.virtual_bus.client import READY_PREFIX
from spray_hil.virtual_bus.codec import CHANNEL_RE, NS_PER_S
from spray_hil.virtual_bus.faults import FaultScript
from spray_hil.virtual_bus.local_link import LOOPBACK_HOSTS, local_address
from spray_hil.virtual_bus.local_link import supported as local_link_supported
from spray_hil.virtual_bus.session import CLIENT_KEYS, ClientSession, SessionLimits

__all__ = ["STATS_SCHEMA", "FineEpollSelector", "LoopClock", "SocketcandHub", "new_event_loop", "run"]

log = logging.getLogger(__name__)
T = TypeVar("T")

STATS_SCHEMA = "spray_hil.virtual_bus.hub_stats/1"
_CLOSED_KEPT = 256


#: below this, a loop timeout is waited to the microsecond (above it a millisecond more is harmless)
_FINE_TIMEOUT_S = 0.010


class FineEpollSelector(selectors.EpollSelector):
    """epoll whose short timeouts are kept to the microsecond.

    ``epoll_wait`` counts whole milliseconds and Python rounds a timeout up to the next one, so
    every asyncio timer due in less than 1 ms fires about 1 ms late: with bit-rate emulation each
    frame's end-of-frame timer (75..160 µs at 1 Mbit/s) then took a whole millisecond, and a 500 Hz
    cycle's five frames took longer than its period.  A short wait is done by ``select()`` on the
    epoll descriptor itself (readable when an event is ready; microsecond timeout), then the ready
    events are collected without waiting.

    A wait of a millisecond or more first waits its whole milliseconds less half of one in
    ``epoll_wait`` itself (rounded up, never past the deadline): most waits end with an event
    before it (the next control cycle's write), which then costs one system call instead of two;
    only a wait that reaches that point waits the rest to the microsecond as above.
    """

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        if timeout is not None and 0 < timeout < _FINE_TIMEOUT_S:
            whole_ms = int(timeout * 1000)
            if whole_ms >= 1:
                deadline = time.monotonic() + timeout
                ready = super().select((whole_ms - 0.5) / 1000)  # epoll rounds it up to whole_ms: not later than asked
                if ready:
                    return ready
                timeout = deadline - time.monotonic()
            if timeout > 0:
                with contextlib.suppress(InterruptedError):  # a signal ends the wait early: the loop looks again
                    select.select([self._selector.fileno()], [], [], timeout)  # type: ignore[attr-defined]
            timeout = 0
        return super().select(timeout)


def new_event_loop() -> asyncio.AbstractEventLoop:
    """The hub's event loop: asyncio's selector loop on :class:`FineEpollSelector`."""
    return asyncio.SelectorEventLoop(FineEpollSelector())


def run(coro: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run`` on the hub's own event loop (:func:`new_event_loop`)."""
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(coro)


class LoopClock:
    """The channels' :class:`~spray_hil.virtual_bus.channel.Clock` on an asyncio loop: monotonic
    nanoseconds since ``start_ns`` (the loop's own clock, so timers and readings agree)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, start_ns: int) -> None:
        self.loop, self.start_ns = loop, start_ns

    def now_ns(self) -> int:
        return time.monotonic_ns() - self.start_ns

    def wall_ns(self) -> int:
        return time.time_ns()

    def call_at_ns(self, t_ns: int, callback: Callable[..., None], *args: Any) -> None:
        self.loop.call_at((self.start_ns + t_ns) / NS_PER_S, callback, *args)


class SocketcandHub:
    """The hub.  ``with SocketcandHub(port=0) as hub:`` serves from a background thread;
    :meth:`serve` runs it on the caller's event loop (as :func:`main` does)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, bitrate_bps: int = 1_000_000,
                 emulate_bitrate: bool = False, faults: FaultScript | None = None,
                 channels: Iterable[str] | None = None, client_queue_frames: int = 4096,
                 tx_queue_frames: int = 64, max_message_chars: int = 256,
                 handshake_grace_s: float = 0.2, handshake_timeout_s: float | None = 30.0,
                 max_clients: int = 128, socket_sndbuf_bytes: int | None = 128 * 1024,
                 stats_path: str | Path | None = None,
                 stats_interval_s: float | None = None, local_socket: bool = True) -> None:
        def at_least(value: float | None, low: float, optional: bool = False) -> bool:
            return (optional and value is None) or (value is not None and value >= low)

        checks = {"port": (port, 0 <= port <= 65535), "bitrate_bps": (bitrate_bps, bitrate_bps >= 1),
                  "client_queue_frames": (client_queue_frames, at_least(client_queue_frames, 1)),
                  "tx_queue_frames": (tx_queue_frames, at_least(tx_queue_frames, 2)),
                  "max_message_chars": (max_message_chars, at_least(max_message_chars, 64)),
                  "handshake_grace_s": (handshake_grace_s, at_least(handshake_grace_s, 0)),
                  "handshake_timeout_s": (handshake_timeout_s, at_least(handshake_timeout_s, 1e-3, True)),
                  "max_clients": (max_clients, at_least(max_clients, 1)),
                  "socket_sndbuf_bytes": (socket_sndbuf_bytes, at_least(socket_sndbuf_bytes, 4096, True)),
                  "stats_interval_s": (stats_interval_s, at_least(stats_interval_s, 1e-3, True))}
        bad = [f"{name}={value!r}" for name, (value, ok) in checks.items() if not ok]
        if bad:
            raise ConfigError(f"SocketcandHub: out of range: {', '.join(bad)}")
        self.channels = frozenset(channels) if channels is not None else None
        for name in self.channels or ():
            if not CHANNEL_RE.match(name):
                raise ConfigError(f"SocketcandHub: invalid channel name {name!r} "
                                  "([A-Za-z0-9_.-], at most 16 characters)")
        self.host, self.port, self.faults = host, port, faults
        # also listen on the local socket of the TCP port (virtual_bus/local_link.py) when bound to loopback
        self.local_socket = local_socket and host in LOOPBACK_HOSTS and local_link_supported()
        self.local_address: str | None = None
        self.bitrate_bps, self.emulate_bitrate = bitrate_bps, emulate_bitrate
        self.client_queue_frames, self.tx_queue_frames = client_queue_frames, tx_queue_frames
        self.max_message_chars, self.handshake_grace_s = max_message_chars, handshake_grace_s
        self.handshake_timeout_s, self.max_clients = handshake_timeout_s, max_clients
        self.socket_sndbuf_bytes = socket_sndbuf_bytes
        self._session_limits = SessionLimits(
            queue_frames=client_queue_frames, max_message_chars=max_message_chars,
            handshake_grace_s=handshake_grace_s, handshake_timeout_s=handshake_timeout_s,
            socket_sndbuf_bytes=socket_sndbuf_bytes)
        self._channel_limits = ChannelLimits(bitrate_bps=bitrate_bps, emulate_bitrate=emulate_bitrate,
                                             tx_queue_frames=tx_queue_frames)
        self._clock: LoopClock | None = None
        self.stats_path = Path(stats_path) if stats_path is not None else None
        self.stats_interval_s = stats_interval_s
        self._start_ns = time.monotonic_ns()
        self._clients: dict[ClientSession, None] = {}
        self._ports: list[LocalPort] = []  # in-process nodes (attached drives)
        self._closed: deque[dict[str, Any]] = deque(maxlen=_CLOSED_KEPT)
        self._closed_totals = dict.fromkeys(CLIENT_KEYS, 0)
        self._hub_counts = dict.fromkeys(("connections", "clients_rejected", "handshake_timeouts"), 0)
        self._bus: dict[str, Channel] = {}
        self._next_id = 0
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._final: dict[str, Any] | None = None

    # -- lifecycle ------------------------------------------------------------------
    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, timeout_s: float = 10.0) -> Self:
        """Serve from a daemon thread; returns once listening (``self.port`` is then bound)."""
        if self._thread is not None:
            raise BusError("SocketcandHub already started")
        self._thread = threading.Thread(target=lambda: run(self._thread_main()),
                                        name="socketcand-hub", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self._error is not None:
            self.close()
            raise BusError(f"socketcand hub did not start on {self.host}:{self.port}: {self._error}")
        return self

    async def _thread_main(self) -> None:
        try:
            await self.serve(ready=lambda _hub: self._ready.set())
        except BaseException as exc:  # reported to start(); a thread must not die silently
            self._error = exc
            self._ready.set()

    def close(self) -> None:
        """Stop serving and join the thread; safe to call twice."""
        loop, stop = self._aloop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:
                pass  # the loop ended meanwhile
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)

    def request_stop(self) -> None:
        """Ask :meth:`serve` to return (call from the loop thread, e.g. a signal handler)."""
        if self._stop is not None:
            self._stop.set()

    async def serve(self, ready: Callable[[SocketcandHub], None] | None = None) -> None:
        """Listen until :meth:`request_stop`/:meth:`close`; then close every client."""
        self._aloop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._start_ns = time.monotonic_ns()
        self._clock = LoopClock(self._aloop, self._start_ns)
        try:
            server = await self._aloop.create_server(self._make_session, self.host, self.port,
                                                     reuse_address=True)
        except OSError as exc:
            raise BusError(f"socketcand hub cannot listen on {self.host}:{self.port}: {exc}") from exc
        self.port = server.sockets[0].getsockname()[1]
        local = None
        if self.local_socket:
            try:
                local = await self._aloop.create_unix_server(self._make_session, local_address(self.port))
                self.local_address = local_address(self.port)
            except OSError as exc:  # taken (another hub's stale port?) or refused: TCP serves alone
                log.warning("socketcand hub: no local socket for port %d (%s); TCP only", self.port, exc)
        ticker = asyncio.ensure_future(self._stats_ticker()) if self.stats_interval_s else None
        try:
            if ready is not None:
                ready(self)
            await self._stop.wait()
        finally:
            server.close()
            if local is not None:
                local.close()
            if ticker is not None:
                ticker.cancel()
            for port in self._ports:
                port.detach()
            for channel in self._bus.values():
                channel.close()
            for session in list(self._clients):
                session.close()
            await asyncio.sleep(0)
            self._final = self._snapshot()
            self._write_stats_file(self._final)

    def ready_line(self) -> str:
        """The line a hub process prints once it listens (the rig and tools parse ``port=``)."""
        local = "" if self.local_address is None else " local=" + self.local_address.replace("\0", "@")
        return f"{READY_PREFIX} host={self.host} port={self.port} pid={os.getpid()}{local}"

    async def _stats_ticker(self) -> None:
        assert self.stats_interval_s is not None
        while True:
            await asyncio.sleep(self.stats_interval_s)
            snap = self._snapshot()
            if self.stats_path is not None:
                self._write_stats_file(snap)
            else:
                t = snap["totals"]
                print(f"socketcand-hub stats uptime_s={snap['uptime_s']:.1f} clients={t['clients_active']} "
                      f"frames_routed={t['frames_routed']} queue_drops={t['queue_drops']} "
                      f"bad_lines={t['bad_lines']}", file=sys.stderr, flush=True)

    def _write_stats_file(self, snap: dict[str, Any]) -> None:
        if self.stats_path is None:
            return
        tmp = self.stats_path.with_name(self.stats_path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(snap, indent=1) + "\n", encoding="utf-8")
            os.replace(tmp, self.stats_path)
        except OSError as exc:
            log.error("socketcand hub cannot write stats file %s: %s", self.stats_path, exc)

    # -- queries (any thread) ---------------------------------------------------------
    def elapsed_ns(self) -> int:
        """Nanoseconds since the hub started serving: the clock of fault windows."""
        return time.monotonic_ns() - self._start_ns

    def stats(self) -> dict[str, Any]:
        """A consistent snapshot (keys in the module docstring); the final one after close."""
        loop = self._aloop
        if self._final is not None or loop is None or loop.is_closed():
            return self._final if self._final is not None else self._snapshot()
        if self._thread is None or threading.current_thread() is self._thread:
            return self._snapshot()

        async def snap() -> dict[str, Any]:
            return self._snapshot()
        try:
            return asyncio.run_coroutine_threadsafe(snap(), loop).result(timeout=10.0)
        except (RuntimeError, concurrent.futures.CancelledError):  # the loop ended meanwhile
            return self._final if self._final is not None else self._snapshot()

    def frames_routed(self, channel: str | None = None) -> int:
        """Frames put on ``channel`` (all channels if None) -- compare with frames logged."""
        chans = self.stats()["channels"]
        return sum(c["frames_routed"] for name, c in chans.items() if channel in (None, name))

    def wait_for_clients(self, count: int, channel: str = "can0", timeout_s: float = 10.0) -> None:
        """Block until ``count`` raw-mode clients are on ``channel``; TimeoutError_ otherwise."""
        deadline = time.monotonic() + timeout_s
        while True:
            have = self.stats()["channels"].get(channel, {}).get("clients", 0)
            if have >= count:
                return
            if time.monotonic() > deadline:
                raise TimeoutError_(f"{count} clients expected on {channel!r}, {have} after {timeout_s} s")
            time.sleep(0.01)

    def _snapshot(self) -> dict[str, Any]:
        uptime_s = self.elapsed_ns() / NS_PER_S
        chans = {name: ch.snapshot(uptime_s) for name, ch in sorted(self._bus.items())}
        totals = dict(self._closed_totals)
        active = [c.snapshot() for c in self._clients]
        for snap in active:
            for key in CLIENT_KEYS:
                totals[key] += snap[key]
        totals.update(self._hub_counts, clients_active=len(active),
                      frames_routed=sum(c["frames_routed"] for c in chans.values()),
                      bus_bits=sum(c["bus_bits"] for c in chans.values()))
        return {"schema": STATS_SCHEMA, "host": self.host, "port": self.port, "uptime_s": uptime_s,
                "bitrate_bps": self.bitrate_bps, "emulate_bitrate": self.emulate_bitrate,
                "fault_seed": self.faults.seed if self.faults is not None else None,
                "totals": totals, "channels": chans, "clients": active + list(self._closed)}

    # -- the sessions' host (loop thread) ---------------------------------------------
    def _make_session(self) -> ClientSession:
        self._next_id += 1
        return ClientSession(self, self._next_id, self._session_limits)

    def admit(self, session: ClientSession) -> bool:
        self._hub_counts["connections"] += 1
        if len(self._clients) >= self.max_clients:
            self._hub_counts["clients_rejected"] += 1
            return False
        self._clients[session] = None
        return True

    def forget(self, session: ClientSession) -> None:
        if self._clients.pop(session, 0) is None:  # it had been admitted
            for key in CLIENT_KEYS:
                self._closed_totals[key] += session.c[key]
            self._closed.append(session.snapshot())

    def attach(self, port: LocalPort, node: AttachedNode, timeout_s: float = 10.0) -> None:
        """Put ``node`` on the bus through ``port`` (:mod:`~spray_hil.virtual_bus.attached`); any thread, once started.

        The node then runs on the hub's loop thread until the hub stops.
        """
        loop = self._aloop
        if loop is None or loop.is_closed():
            raise BusError("SocketcandHub.attach: the hub is not serving")

        async def join() -> None:
            channel = self.open_channel(port.channel_name)
            if channel is None:
                raise BusError(f"SocketcandHub.attach: bus {port.channel_name!r} is not allowed on this hub")
            port.attach(channel, node)
            self._ports.append(port)
        asyncio.run_coroutine_threadsafe(join(), loop).result(timeout=timeout_s)

    def open_channel(self, name: str) -> Channel | None:
        if not CHANNEL_RE.match(name) or (self.channels is not None and name not in self.channels):
            return None
        if name not in self._bus:
            assert self._clock is not None
            self._bus[name] = Channel(name, self._channel_limits, self._clock, self.faults)
        return self._bus[name]

    def stats_snapshot(self) -> dict[str, Any]:
        return self._snapshot()

    def note(self, event: str) -> None:
        self._hub_counts[event] += 1

