"""A CAN hub speaking the socketcand ASCII protocol on TCP (127.0.0.1 by default).

Every process gets a real python-can bus with stock python-can code::

    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")

Protocol subset (https://github.com/linux-can/socketcand/blob/master/doc/protocol.md):

* on connect the hub sends ``< hi >``; ``< open NAME >`` joins bus NAME (``[A-Za-z0-9_.-]``,
  at most 16 characters; restricted to ``channels`` when given) and answers ``< ok >``, else
  ``< error could not open bus >`` and closes, as socketcand does;
* ``< rawmode >`` / ``< bcmmode >`` answer ``< ok >``; only raw-mode clients receive frames;
  BCM jobs (add/update/delete/filter/subscribe) are not implemented;
* ``< send ID DLC B0 .. Bn >`` (ID 1..8 hex digits, exactly 8 = extended id; DLC 0..8; one
  1-2 digit hex token per byte) and ``< sendrtr ID DLC >`` send one classical frame, in BCM and
  raw mode.  Malformed sends are counted in ``bad_lines`` and ignored, like socketcand (python-
  can's client raises on any ``< error ... >`` it cannot parse).  The stock client cannot send
  RTR frames (it writes them as a data frame with no bytes, which is rejected);
* to raw-mode clients: ``< frame ID SECS.USECS HEXDATA >`` (ID as %03X / %08X),
  ``< rtr ID SECS.USECS DLC >``, ``< error CLASS SECS.USECS >`` (CLASS = Linux can/error.h
  class, e.g. 040 bus-off, 100 restarted); timestamps are wall-clock at delivery;
* ``< echo >`` is echoed; unknown commands get ``< error unknown command >``;
* extension: ``< stats >`` (any mode) answers ``< stats {JSON} >`` (see :func:`query_stats`).

Routing: a frame reaches every OTHER raw-mode client on the same bus name, never its sender --
a Linux raw CAN socket does not receive its own frames, so socketcand does not echo either.

Framing is by ``<`` ... ``>`` (no newlines needed); split, coalesced, garbage, unterminated or
over-long (> ``max_message_chars``) input is counted (``bad_lines``, ``garbage_bytes``) and
discarded.  Each client has a bounded outgoing queue (``client_queue_frames``, behind a fixed
``socket_sndbuf_bytes`` kernel buffer and 64 KiB in the transport): while its socket does not
drain, new frames for it are dropped and counted in its ``queue_drops``.  A slow reader is not
disconnected, and never stalls the bus or the other clients.  Frames for a client are held for
``handshake_grace_s`` after its rawmode ``< ok >`` (released early when it sends anything or
its queue fills): the stock client reads that ``< ok >`` with one ``recv`` and fails if a frame
arrives in the same read.  A client that never opens a bus is closed after
``handshake_timeout_s``; beyond ``max_clients`` connections get ``< error too many clients >``.

Bus model: each frame costs the worst-case stuffed length of :func:`frame_bits`; ``bus_load``
is bits / (bitrate x uptime).  With ``emulate_bitrate`` each bus transmits one frame at a time
for its bit time; pending senders' head frames arbitrate by id, and a sender with
``tx_queue_frames`` pending is not read (TCP back-pressure throttles it, like a full tx queue).
Faults (:mod:`spray_hil.virtual_bus.faults`, times = seconds since the hub started) apply as a frame
leaves the wire: bus-off suppresses it (no bus bits), a drop loses it (its bits still count),
latency delays it (delivery stays FIFO), duplicates follow the original, reordering holds a
frame back behind later ones; injected error frames go to every raw-mode client.

Readiness and stats contract (``python -m spray_hil.virtual_bus.hub`` / :func:`main`): once listening,
stdout gets one line ``socketcand-hub ready host=H port=P pid=N`` (:func:`parse_ready_line`).
SIGINT/SIGTERM stop it cleanly (exit 0; 2 = bad arguments or fault script, 1 = cannot bind).
``--stats-file F`` rewrites F atomically every ``--stats-interval`` s and on exit;
``--stats-json`` prints the final stats as one JSON line on stdout.  Stats keys:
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

import argparse
import asyncio
import concurrent.futures
import json
import logging
import os
import re
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Self

from spray_hil.errors import BusError, ConfigError, TimeoutError_
from spray_hil.hil_config import SOCKETCAND_DEFAULT_PORT
from spray_hil.virtual_bus.faults import FaultScript, load_fault_script
from spray_hil.virtual_bus.hub_core import (
    CHANNEL_RE, CLIENT_KEYS, NS_PER_S, CanFrame, HubChannel, HubClient, frame_bits, parse_frame_command,
)

__all__ = ["DEFAULT_PORT", "READY_PREFIX", "STATS_SCHEMA", "CanFrame", "SocketcandHub", "frame_bits",
           "main", "parse_ready_line", "query_stats"]

log = logging.getLogger(__name__)

DEFAULT_PORT = SOCKETCAND_DEFAULT_PORT
READY_PREFIX = "socketcand-hub ready"
STATS_SCHEMA = "spray_hil.virtual_bus.hub_stats/1"
_CLOSED_KEPT = 256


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
                 stats_interval_s: float | None = None) -> None:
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
        self.bitrate_bps, self.emulate_bitrate = bitrate_bps, emulate_bitrate
        self.client_queue_frames, self.tx_queue_frames = client_queue_frames, tx_queue_frames
        self.max_message_chars, self.handshake_grace_s = max_message_chars, handshake_grace_s
        self.handshake_timeout_s, self.max_clients = handshake_timeout_s, max_clients
        self.socket_sndbuf_bytes = socket_sndbuf_bytes
        self.stats_path = Path(stats_path) if stats_path is not None else None
        self.stats_interval_s = stats_interval_s
        self._start_ns = time.monotonic_ns()
        self._clients: dict[HubClient, None] = {}
        self._closed: deque[dict[str, Any]] = deque(maxlen=_CLOSED_KEPT)
        self._closed_totals = dict.fromkeys(CLIENT_KEYS, 0)
        self._hub_counts = dict.fromkeys(("connections", "clients_rejected", "handshake_timeouts"), 0)
        self._bus: dict[str, HubChannel] = {}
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
        self._thread = threading.Thread(target=lambda: asyncio.run(self._thread_main()),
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
        try:
            server = await self._aloop.create_server(self._make_client, self.host, self.port,
                                                     reuse_address=True)
        except OSError as exc:
            raise BusError(f"socketcand hub cannot listen on {self.host}:{self.port}: {exc}") from exc
        self.port = server.sockets[0].getsockname()[1]
        ticker = asyncio.ensure_future(self._stats_ticker()) if self.stats_interval_s else None
        try:
            if ready is not None:
                ready(self)
            await self._stop.wait()
        finally:
            server.close()
            for task in [ticker] + [ch.wire_task for ch in self._bus.values()]:
                if task is not None:
                    task.cancel()
            for client in list(self._clients):
                client.held = False
                client.flush()
                if client.transport is not None:
                    client.transport.close()
            await asyncio.sleep(0)
            self._final = self._snapshot()
            self._write_stats_file(self._final)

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

    def _loop(self) -> asyncio.AbstractEventLoop:
        assert self._aloop is not None
        return self._aloop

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

    # -- connections and protocol (loop thread) ----------------------------------------
    def _make_client(self) -> HubClient:
        self._next_id += 1
        return HubClient(self, self._next_id)

    def _on_connect(self, client: HubClient) -> None:
        assert client.transport is not None
        self._hub_counts["connections"] += 1
        if len(self._clients) >= self.max_clients:
            self._hub_counts["clients_rejected"] += 1
            client.state = "closed"
            client.transport.write(b"< error too many clients >")
            client.transport.close()
            return
        self._clients[client] = None
        client.transport.write(b"< hi >")
        client.c["tcp_bytes_out"] += 6
        if self.handshake_timeout_s is not None:
            self._loop().call_later(self.handshake_timeout_s, self._handshake_deadline, client)

    def _handshake_deadline(self, client: HubClient) -> None:
        if client.state == "nobus" and client.transport is not None:
            self._hub_counts["handshake_timeouts"] += 1
            client.transport.close()

    def _on_disconnect(self, client: HubClient) -> None:
        if self._clients.pop(client, 0) is None:  # it had been registered
            if client.channel is not None:
                client.channel.raw.pop(client, None)
            for key in CLIENT_KEYS:
                self._closed_totals[key] += client.c[key]
            self._closed.append(client.snapshot())

    def _handle(self, client: HubClient, raw: bytes) -> None:
        try:
            words = raw[1:-1].decode("ascii").split()
        except UnicodeDecodeError:
            words = []
        if not words:
            client.c["bad_lines"] += 1
            return
        if client.held:  # it talks, so it has read the rawmode "< ok >"
            client.release()
        cmd, args = words[0], words[1:]
        if cmd == "echo" and not args:
            client.reply(b"< echo >")
        elif cmd == "stats" and not args:
            client.reply(b"< stats " + json.dumps(self._snapshot(), separators=(",", ":")).encode() + b" >")
        elif client.state == "nobus" and cmd == "open" and len(args) == 1:
            self._open(client, args[0])
        elif client.state != "nobus" and cmd in ("send", "sendrtr"):
            try:
                frame = parse_frame_command(cmd, args)
            except ValueError as exc:
                client.c["bad_lines"] += 1
                log.debug("client %d (%s): ignored %r: %s", client.id, client.peer, raw, exc)
                return
            assert client.channel is not None
            client.c["frames_in"] += 1
            client.c["data_bytes_in"] += len(frame.data)
            client.channel.c["frames_in"] += 1
            client.channel.transmit(frame, client)
        elif client.state != "nobus" and cmd in ("rawmode", "bcmmode") and not args:
            assert client.channel is not None
            client.reply(b"< ok >")
            if cmd == "rawmode" and client.state != "raw":
                client.state = "raw"
                client.channel.raw[client] = None
                client.held = self.handshake_grace_s > 0
                if client.held:
                    self._loop().call_later(self.handshake_grace_s, client.release)
            elif cmd == "bcmmode":
                client.state = "bcm"
                client.channel.raw.pop(client, None)
        else:
            client.c["bad_lines"] += 1
            client.reply(b"< error unknown command >")

    def _open(self, client: HubClient, name: str) -> None:
        if not CHANNEL_RE.match(name) or (self.channels is not None and name not in self.channels):
            client.reply(b"< error could not open bus >")
            assert client.transport is not None
            client.transport.close()
            return
        if name not in self._bus:
            self._bus[name] = HubChannel(self, name)
        client.channel, client.state = self._bus[name], "bcm"
        client.reply(b"< ok >")


def _read_until(sock: socket.socket, suffix: bytes, where: str) -> bytes:
    buf = b""
    while not buf.endswith(suffix):
        chunk = sock.recv(65536)
        if not chunk:
            raise BusError(f"hub at {where} closed the connection while {suffix!r} was expected")
        buf += chunk
    return buf


def query_stats(host: str, port: int, timeout_s: float = 5.0) -> dict[str, Any]:
    """Live stats of a running hub over its own port (``< stats >``); BusError on failure."""
    where = f"{host}:{port}"
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            _read_until(sock, b"< hi >", where)
            sock.sendall(b"< stats >")
            buf = _read_until(sock, b"} >", where)
    except OSError as exc:
        raise BusError(f"cannot query hub stats at {where}: {exc}") from exc
    try:
        return dict(json.loads(buf[buf.find(b"< stats ") + 8:-2]))
    except (ValueError, TypeError) as exc:
        raise BusError(f"hub at {where} sent unreadable stats: {exc}") from exc


def parse_ready_line(line: str) -> tuple[str, int] | None:
    """``(host, port)`` from the hub's readiness line, None for any other line."""
    m = re.match(re.escape(READY_PREFIX) + r" host=(\S+) port=(\d+)", line.strip())
    return (m.group(1), int(m.group(2))) if m else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m spray_hil.virtual_bus.hub",
                                description="socketcand-protocol CAN hub on loopback")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="0 picks a free port")
    p.add_argument("--channel", action="append", help="allowed bus name (repeatable; default any)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s for bus load and emulation")
    p.add_argument("--emulate-bitrate", action="store_true", help="serialise frames at the bit rate")
    p.add_argument("--faults", metavar="FILE|NAME", help="fault script: a YAML file or a built-in name (realistic, harsh)")
    p.add_argument("--stats-file", type=Path, help="stats JSON, rewritten every interval and on exit")
    p.add_argument("--stats-interval", type=float, help="seconds between stats writes")
    p.add_argument("--stats-json", action="store_true", help="print final stats JSON on stdout")
    p.add_argument("--client-queue", type=int, default=4096, help="frames queued per client")
    p.add_argument("--handshake-timeout", type=float, default=30.0, help="0 disables")
    p.add_argument("--max-clients", type=int, default=128)
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        faults = load_fault_script(args.faults) if args.faults is not None else None
        hub = SocketcandHub(args.host, args.port, bitrate_bps=args.bitrate,
                            emulate_bitrate=args.emulate_bitrate, faults=faults, channels=args.channel,
                            client_queue_frames=args.client_queue, max_clients=args.max_clients,
                            handshake_timeout_s=args.handshake_timeout or None,
                            stats_path=args.stats_file, stats_interval_s=args.stats_interval)
    except ConfigError as exc:
        print(f"socketcand-hub: error: {exc}", file=sys.stderr)
        return 2

    def ready(h: SocketcandHub) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, h.request_stop)
        print(f"{READY_PREFIX} host={h.host} port={h.port} pid={os.getpid()}", flush=True)

    try:
        asyncio.run(hub.serve(ready=ready))
    except BusError as exc:
        print(f"socketcand-hub: error: {exc}", file=sys.stderr)
        return 1
    if args.stats_json:
        print(json.dumps(hub.stats(), separators=(",", ":")), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
