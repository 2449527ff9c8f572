"""The hub's local socket: the same link as its TCP port, over a Unix socket of the same machine.

Why: on loopback every control cycle crosses the TCP stack twice per direction (segments, ACKs,
timers) for bytes that never leave the host. A Unix stream socket carries them as a plain copy
between the two processes: on this project's build machine a bare request/answer round trip
costs each end about a quarter less CPU and its median is 10–15 µs shorter
(docs/performance.md, third round). PostgreSQL and X11 do the same for a local "localhost".

The socket lives in Linux's abstract namespace (no file to create, clean up or protect beyond
what the loopback port already allows), named after the hub's TCP port, so a client that was
told ``127.0.0.1:PORT`` finds it without being told anything else. Where there is no abstract
namespace (other kernels) the hub listens on TCP only and clients use TCP.
"""

from __future__ import annotations

import socket
import sys

#: hosts for which a client tries the hub's local socket first
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})


def local_address(port: int) -> str:
    """The hub's abstract Unix socket address for its TCP ``port`` (leading NUL: abstract namespace)."""
    return f"\0spray-hil-hub/{int(port)}"


def supported() -> bool:
    return sys.platform.startswith("linux") and hasattr(socket, "AF_UNIX")


def connect_local(host: str, port: int, timeout_s: float) -> socket.socket | None:
    """A connected socket to the hub's local socket for ``host:port``, or None (not local, none listening)."""
    if host not in LOOPBACK_HOSTS or not supported():
        return None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(local_address(port))
    except OSError:
        sock.close()
        return None
    return sock
