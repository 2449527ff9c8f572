"""Helpers for the safety tests: a bus sniffer and controller processes.

Builds on :mod:`spray_hil.runtime.rig` (hub, drives, controller, configs) for the
multi-process rigs; everything here is real: socketcand clients of the real
hub, real ``spray-hil`` processes, real signals.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

from spray_hil.drivers.transport import TransportConfig, frame_to_message, message_to_frame, open_bus
from spray_hil.errors import FrameError
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    DriveState,
    FrameRejected,
    Heartbeat,
    ProtocolConfig,
    VoltageCommand,
    decode,
)

from spray_hil.runtime.rig import Child, start_controller as _start_run

__all__ = ["PROTO", "Sniffer", "start_controller", "cpu_seconds"]

PROTO = ProtocolConfig(voltage_limit_v=24.0)


class Sniffer:
    """A socketcand client of the hub that records every frame it receives (and can send).

    The hub never echoes a frame to its sender, so what this records is
    exactly the traffic of the other processes.
    """

    def __init__(self, port: int) -> None:
        self.bus = open_bus(TransportConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0"))
        self._lock = threading.Lock()
        self._frames: list[CanFrame] = []
        self._stop = threading.Event()
        self._send_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="sniffer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.02)
            except Exception:  # noqa: BLE001 - the hub went away: the recording simply ends
                return
            if msg is None:
                continue
            try:
                frame = message_to_frame(msg, time.monotonic_ns())
            except FrameError:
                continue
            with self._lock:
                self._frames.append(frame)

    def send(self, frame: CanFrame) -> None:
        with self._send_lock:
            self.bus.send(frame_to_message(frame))

    def frames(self, since_ns: int = 0) -> list[CanFrame]:
        with self._lock:
            return [f for f in self._frames if f.timestamp_ns >= since_ns]

    def decoded(self, kind: type, since_ns: int = 0) -> list[tuple[int, Any]]:
        out = []
        for f in self.frames(since_ns):
            try:
                msg = decode(f, PROTO)
            except FrameRejected:
                continue
            if isinstance(msg, kind):
                out.append((f.timestamp_ns, msg))
        return out

    def heartbeats(self, since_ns: int = 0) -> list[tuple[int, Heartbeat]]:
        return self.decoded(Heartbeat, since_ns)

    def commands(self, since_ns: int = 0) -> list[tuple[int, VoltageCommand]]:
        return self.decoded(VoltageCommand, since_ns)

    def states_seen(self, since_ns: int = 0) -> dict[int, set[DriveState]]:
        seen: dict[int, set[DriveState]] = {}
        for _, hb in self.heartbeats(since_ns):
            seen.setdefault(hb.node_id, set()).add(hb.state)
        return seen

    def latest_state(self, node: int, since_ns: int = 0) -> Heartbeat | None:
        beats = [hb for _, hb in self.heartbeats(since_ns) if hb.node_id == node]
        return beats[-1] if beats else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001 - a dead hub makes shutdown fail; nothing left to release
            pass


def start_controller(cfg: Path, port: int, *extra: str, duration_s: float = 60) -> Child:
    """A real-time ``spray-hil run`` on the hub at ``port``, without telemetry or log."""
    return _start_run(port, "realtime", "--duration", str(duration_s), "--no-telemetry", "--no-log", *extra, config=cfg)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
