"""Helpers for the safety tests: a bus sniffer, a stderr watcher, controller processes.

Builds on ``tests/runtime/hil_procs.py`` (hub, drives, configs) for the
multi-process rigs; everything here is real: socketcand clients of the real
hub, real ``spray-hil`` processes, real signals.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "runtime"))

from hil_procs import ROOT, Child, bus_args, last_json, start_drives, start_hub, write_config  # noqa: E402

from spray_hil.drivers.transport import TransportConfig, frame_to_message, message_to_frame, open_bus  # noqa: E402
from spray_hil.errors import FrameError  # noqa: E402
from spray_hil.frames import CanFrame  # noqa: E402
from spray_hil.protocol import (  # noqa: E402
    DriveState,
    FrameRejected,
    Heartbeat,
    ProtocolConfig,
    VoltageCommand,
    decode,
)

__all__ = [
    "ROOT", "Child", "bus_args", "last_json", "start_drives", "start_hub", "write_config",
    "PROTO", "Sniffer", "LineWatcher", "relaxed_hil", "start_controller", "cpu_seconds", "wait_until",
]

PROTO = ProtocolConfig(voltage_limit_v=24.0)


def relaxed_hil(**drive_logic: Any) -> dict[str, Any]:
    """A ``hil:`` section for real-time rigs on a loaded 2-core machine."""
    return {
        "drive_logic": {"watchdog_timeout_ns": 300_000_000, **drive_logic},
        "loop": {"feedback_timeout_fraction": 2.0, "max_missed_feedback": 50, "max_stall_s": 0.25},
    }


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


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


class LineWatcher:
    """Collects a child's stderr lines in a thread (so its pipe never fills)."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[tuple[int, str]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream: Any) -> None:
        for line in stream:
            with self._lock:
                self.lines.append((time.monotonic_ns(), line.rstrip("\n")))

    def count(self, text: str) -> int:
        with self._lock:
            return sum(1 for _, line in self.lines if text in line)

    def wait_for(self, text: str, timeout_s: float, occurrence: int = 1) -> int:
        """Monotonic ns when ``text`` appeared for the ``occurrence``-th time."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                hits = [t for t, line in self.lines if text in line]
            if len(hits) >= occurrence:
                return hits[occurrence - 1]
            if time.monotonic() > deadline:
                raise AssertionError(f"no {text!r} (x{occurrence}) on stderr within {timeout_s} s:\n{self.text()[-3000:]}")
            time.sleep(0.02)

    def text(self) -> str:
        with self._lock:
            return "\n".join(line for _, line in self.lines)

    def join(self, timeout_s: float = 10) -> None:
        self._thread.join(timeout=timeout_s)


def start_controller(cfg: Path, port: int, *extra: str, duration_s: float = 60) -> tuple[subprocess.Popen[str], LineWatcher]:
    argv = [sys.executable, "-m", "spray_hil.cli", "run", "--config", str(cfg), "--duration", str(duration_s), "--json",
            "--no-telemetry", "--no-log", *bus_args(port, "realtime"), *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    assert proc.stderr is not None
    return proc, LineWatcher(proc.stderr)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
