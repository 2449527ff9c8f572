"""Shared parts of the end-to-end telemetry/recording tests: a long controller run, sockets of a process.

The rig (hub, drives, controller, configs) is :mod:`spray_hil.runtime.rig`; the sniffer and
the frame accounting are the soak's (:mod:`spray_hil.bench.soak`).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

from spray_hil.runtime.rig import Child, bus_args, config_with_hil, start_drives, wait_until

__all__ = ["CLI", "ROOT", "LongRun", "lockstep_drives", "listening_sockets", "run_argv"]

ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "spray_hil.cli"]


def run_argv(cfg: Path, port: int, mode: str, duration_s: float, *extra: str) -> list[str]:
    """``spray-hil run`` through the hub at ``port``."""
    return [*CLI, "run", "--config", str(cfg), "--duration", str(duration_s), "--json",
            *bus_args(port, mode), *extra]


def lockstep_drives(port: int, children: list[Child], directory: Path, **hil: Any) -> Path:
    """Write a lockstep asr config (``hil`` sections merged in) and start the drive-sim on it."""
    cfg = config_with_hil("asr", {"loop": {"time_mode": "lockstep"}, **hil}, directory)
    children.append(start_drives(port, "lockstep", config=cfg))
    return cfg


class LongRun:
    """A ``spray-hil run`` with a long duration that the test ends (SIGTERM) once it has seen enough."""

    def __init__(self, argv: list[str], cwd: Path = ROOT) -> None:
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)

    def wait_listening(self, port: int | None = None, timeout_s: float = 60.0) -> None:
        """Until the controller listens (on 127.0.0.1:``port`` if given) for Zenoh."""
        def ready() -> bool:
            if self.proc.poll() is not None:
                return True
            found = listening_sockets(self.proc.pid)
            return ("tcp", "127.0.0.1", port) in found if port is not None else bool(found)
        wait_until(ready, timeout_s, "the controller to listen for Zenoh")
        assert self.proc.poll() is None, self.proc.communicate()

    def finish(self) -> tuple[int, str, str]:
        """SIGTERM (the run stops safely and prints its summary); (exit code, stdout, stderr)."""
        assert self.proc.poll() is None, "the run ended before the test was done"
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=60)
        return self.proc.returncode, out, err

    def __enter__(self) -> LongRun:
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


# ------------------------------------------------------------------ sockets

def _hex_addr(text: str) -> tuple[str, int]:
    addr, port = text.split(":")
    raw = bytes.fromhex(addr)
    if len(raw) == 4:
        ip = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # /proc writes IPv6 as four host-order 32-bit words
        ip = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
    return ip, int(port, 16)


def listening_sockets(pid: int) -> list[tuple[str, str, int]]:
    """``(proto, ip, port)`` of every TCP socket in LISTEN state and every bound UDP socket of ``pid``."""
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in os.listdir(fd_dir):
        try:
            target = os.readlink(fd_dir / fd)
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        table = Path(f"/proc/{pid}/net/{proto}")
        if not table.exists():
            continue
        for line in table.read_text().splitlines()[1:]:
            cols = line.split()
            local, state, inode = cols[1], cols[3], cols[9]
            if inode not in inodes:
                continue
            if proto.startswith("tcp") and state != "0A":  # 0A = LISTEN
                continue
            ip, port = _hex_addr(local)
            found.append((proto, ip, port))
    return found
