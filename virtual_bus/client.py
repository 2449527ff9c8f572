"""Talking to a running hub from outside it: its readiness line and its live statistics.

Blocking helpers for tests, tools and the process rig; the hub's side of both contracts is
in :mod:`spray_hil.virtual_bus.cli` (the line) and :mod:`spray_hil.virtual_bus.session`
(``< stats >``).
"""

from __future__ import annotations

import re
import socket
from typing import Any

from spray_hil.errors import BusError
from spray_hil.virtual_bus import codec

__all__ = ["READY_PREFIX", "parse_ready_line", "query_stats"]

#: The hub prints ``socketcand-hub ready host=H port=P pid=N`` on stdout once listening.
READY_PREFIX = "socketcand-hub ready"
_READY_RE = re.compile(re.escape(READY_PREFIX) + r" host=(\S+) port=(\d+)")


def parse_ready_line(line: str) -> tuple[str, int] | None:
    """``(host, port)`` from the hub's readiness line, None for any other line."""
    m = _READY_RE.match(line.strip())
    return (m.group(1), int(m.group(2))) if m else None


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
            _read_until(sock, codec.HI, where)
            sock.sendall(b"< stats >")
            buf = _read_until(sock, b"} >", where)
    except OSError as exc:
        raise BusError(f"cannot query hub stats at {where}: {exc}") from exc
    try:
        return codec.parse_stats(buf)
    except ValueError as exc:
        raise BusError(f"hub at {where} sent unreadable stats: {exc}") from exc
