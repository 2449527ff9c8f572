"""The machine's floor for a real-time loop: a bare loop that only sleeps to periodic deadlines,
and the bare round trip to another process.

The loop wakes exactly as :class:`~spray_hil.runtime.loop.ControlLoop` does
(:func:`~spray_hil.runtime.loop_run.sleep_until`), under the same ``hil.realtime`` settings, and does
nothing else: its lateness and CPU per cycle are what any loop at that rate pays on this machine
at this moment. ``spray-hil bench hil`` runs it in the same invocation as the rig and reports
the rig beside it. :func:`round_trip` is the other floor of a HIL cycle: at each deadline a
cycle's worth of bytes (three 24-byte records) goes over a Unix stream socket (the hub's local
socket's kind; ``round_trip_tcp_us``: TCP loopback) to a child process that answers at once with two records, as the hub with its attached drives does with
no work in between; its round trip and CPU are what one hop with a wake-up on each side costs
here. ``python -m spray_hil.bench.floor --rate HZ --duration S [--config C]`` prints
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from spray_hil.bench.procfs import machine_percent, machine_ticks
from spray_hil.config import resolve_config
from spray_hil.errors import SprayHilError
from spray_hil.runtime.loop_run import sleep_until
from spray_hil.runtime.realtime import apply_realtime


def bare_loop(rate_hz: float, duration_s: float, spin_ns: int = 0) -> dict[str, Any]:
    """Sleep to ``rate_hz`` deadlines for ``duration_s``; lateness percentiles, late periods, CPU."""
    period_ns = int(round(1e9 / rate_hz))
    n = max(1, int(duration_s * rate_hz))
    late = np.full(n, 0, dtype=np.int64)  # resident before the first deadline
    t0 = time.monotonic_ns() + period_ns
    cpu0 = time.process_time_ns()
    for k in range(n):
        deadline = t0 + k * period_ns
        sleep_until(deadline, spin_ns)
        late[k] = time.monotonic_ns() - deadline
    cpu_ns = time.process_time_ns() - cpu0
    us = late / 1e3
    return {
        "rate_hz": rate_hz, "cycles": n,
        "lateness_us": {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
                        "max": float(us.max())},
        "late_periods": int(np.count_nonzero(late >= period_ns)),
        # the class of the rig's late_samples (SYNCs sent half a period late or more): the machine's
        # own count beside the rig's, like for like
        "late_half_periods": int(np.count_nonzero(late >= period_ns // 2)),
        "cpu_us_per_cycle": cpu_ns / n / 1e3,
    }


def round_trip(rate_hz: float, duration_s: float, realtime: Any = None, link: str = "unix") -> dict[str, Any]:
    """Deadline-paced ping-pong with a forked echo process (see the module docstring).

    ``link``: ``unix``, a Unix stream socket — what a ``sprayhub`` client on the hub's machine
    uses (virtual_bus/local_link.py) — or ``tcp``, TCP loopback with Nagle off.
    """
    import os
    import socket

    if link not in ("unix", "tcp"):
        raise ValueError(f"round_trip: link must be 'unix' or 'tcp', got {link!r}")
    period_ns = int(round(1e9 / rate_hz))
    n = max(1, int(duration_s * rate_hz))
    if link == "tcp":
        server = socket.create_server(("127.0.0.1", 0))
    else:
        server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        server.bind(f"\0spray-hil-floor/{os.getpid()}/{time.monotonic_ns()}")  # abstract: no file
        server.listen(1)
    pid = os.fork()
    if pid == 0:  # the echo: one read, one write, nothing else
        try:
            if realtime is not None:
                apply_realtime(realtime)
            conn, _ = server.accept()
            if link == "tcp":
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            answer = bytes(48)
            while conn.recv(4096):
                conn.send(answer)
        finally:
            os._exit(0)
    try:
        return {"link": link, **_ping(pid, server, n, period_ns, link)}
    finally:
        server.close()


def _ping(pid: int, server: Any, n: int, period_ns: int, link: str) -> dict[str, Any]:
    import os
    import socket

    from spray_hil.bench.procfs import cpu_s

    if link == "tcp":
        sock = socket.create_connection(server.getsockname())
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    else:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.connect(server.getsockname())
    rtt = np.full(n, 0, dtype=np.int64)
    request = bytes(72)
    for _ in range(50):  # the connection, the echo's first wake-ups and page faults are start-up
        sock.send(request)
        got = 0
        while got < 48:
            got += len(sock.recv(4096))
    try:
        t0 = time.monotonic_ns() + period_ns
        child0, cpu0 = cpu_s(pid), time.process_time_ns()
        for k in range(n):
            sleep_until(t0 + k * period_ns)
            sent = time.monotonic_ns()
            sock.send(request)
            got = 0
            while got < 48:
                got += len(sock.recv(4096))
            rtt[k] = time.monotonic_ns() - sent
        cpu_ns, child_s = time.process_time_ns() - cpu0, cpu_s(pid)
    finally:
        sock.close()
        os.waitpid(pid, 0)
    us = rtt / 1e3
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max()),
            "cpu_us_per_cycle": {"caller": cpu_ns / n / 1e3,
                                 "echo": None if child_s is None or child0 is None else (child_s - child0) / n * 1e6}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m spray_hil.bench.floor", description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--config")
    args = p.parse_args(argv)
    if not (0 < args.rate <= 10_000 and 0 < args.duration <= 3600):
        print("floor: error: --rate must be in (0, 10000] Hz and --duration in (0, 3600] s", file=sys.stderr)
        return 2
    try:
        cfg = resolve_config(args.config)
    except SprayHilError as exc:
        print(f"floor: error: {exc}", file=sys.stderr)
        return 2
    report = apply_realtime(cfg.hil.realtime)
    ticks = machine_ticks()
    result = bare_loop(args.rate, args.duration, cfg.hil.loop.spin_us * 1000)
    result["machine"] = machine_percent(ticks, machine_ticks())  # over the bare loop
    # the link the rig's sprayhub clients use on this machine, and TCP loopback beside it
    result["round_trip_us"] = round_trip(args.rate, min(args.duration, 10.0), cfg.hil.realtime, "unix")
    result["round_trip_tcp_us"] = round_trip(args.rate, min(args.duration, 10.0), cfg.hil.realtime, "tcp")
    result["realtime"] = report.as_dict()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    from spray_hil.runtime.lifetime import watch_parent_from_env

    watch_parent_from_env()  # a rig's child ends with the rig
    sys.exit(main())
