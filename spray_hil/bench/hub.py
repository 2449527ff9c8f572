"""``spray-hil bench hub``: what the hub costs per control cycle, beside a direct link.

Two ``sprayhub`` clients in this process play the controller and the drive endpoint at the
control rate through a real hub child (:func:`spray_hil.runtime.rig.start_hub`): each period the
controller writes a SYNC and two commands in one write, the drives thread answers the SYNC with
two feedbacks in one write, and the controller waits for both. The same exchange then runs over a
direct socket pair (the floor: no hub, same records, same threads). Reported: the hub process's
CPU per cycle from the OS (``/proc/PID/stat`` utime + stime over the steady part) and the SYNC →
both feedbacks round trip p50/p99 via the hub and direct; their difference is what the hub adds
for two hops. ``--flood``: a third client floods a high id at full speed meanwhile. Timings are
reported, never asserted (docs/performance.md, "The hub").
"""

from __future__ import annotations

import json
import select
import socket
import threading
import time
from collections.abc import Iterable
from typing import Any, Protocol

import can
import numpy as np

from spray_hil.bench.flood import FLOOD_ID, Flooder
from spray_hil.bench.procfs import cpu_s
from spray_hil.frames import RawFrame
from spray_hil.runtime import rig
from spray_hil.runtime.loop_run import sleep_until
from spray_hil.virtual_bus.fastlink import RECORD, RECORD_SIZE

SYNC_ID, COMMAND_IDS, FEEDBACK_IDS = 0x080, (0x201, 0x202), (0x181, 0x182)
_WARM_S = 1.0


class Link(Protocol):
    """The raw-frame surface both ends use: the ``sprayhub`` bus, or a bare socket (the floor)."""

    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None: ...

    def recv_raw(self, timeout: float | None) -> list[RawFrame]: ...


class SocketLink:
    """The same records over one end of a socket pair, no hub in between."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.pending = sock, bytearray()

    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None:
        self.sock.sendall(b"".join(RECORD.pack(i, len(d), 0, d) for i, d in frames))

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        if len(self.pending) < RECORD_SIZE:
            if not select.select([self.sock], [], [], timeout)[0]:
                return []
            chunk = self.sock.recv(64 * RECORD_SIZE)
            if not chunk:
                raise ConnectionError("peer closed")
            self.pending += chunk
        usable = len(self.pending) - len(self.pending) % RECORD_SIZE
        out = list(RECORD.iter_unpack(memoryview(self.pending)[:usable]))
        del self.pending[:usable]
        return out


def _drives(link: Link, stop: threading.Event) -> None:
    """Answer every SYNC with two feedbacks in one write (the drive endpoint's shape)."""
    while not stop.is_set():
        try:
            frames = link.recv_raw(0.05)
        except (can.CanError, OSError):
            return
        for frame in frames:
            if frame[0] == SYNC_ID:  # the feedbacks echo the SYNC counter, as the drives do
                link.send_raw([(i, frame[3][:1] + bytes(7)) for i in FEEDBACK_IDS])


def exchange(ctl: Link, drv: Link, rate_hz: float, duration_s: float,
             on_steady: Any = None) -> dict[str, Any]:
    """Run the controller side for ``duration_s``; round-trip percentiles and missed cycles."""
    stop = threading.Event()
    drives = threading.Thread(target=_drives, args=(drv, stop), name="bench-drives", daemon=True)
    drives.start()
    period_ns = round(1e9 / rate_hz)
    timeout_s = 0.8 / rate_hz
    n, warm = int(duration_s * rate_hz), int(_WARM_S * rate_hz)
    rtt = np.zeros(n, dtype=np.int64)
    missed = 0
    # the controller's order on the wire: the commands, then the SYNC that latches them
    cycle = [(COMMAND_IDS[0], bytes(7)), (COMMAND_IDS[1], bytes(7)), (SYNC_ID, b"\0\0")]
    t0 = time.monotonic_ns() + period_ns
    try:
        for k in range(warm + n):
            if k == warm and on_steady is not None:
                on_steady()
            sleep_until(t0 + k * period_ns)
            sent = time.monotonic_ns()
            echo = k & 0xFF
            cycle[2] = (SYNC_ID, bytes((echo, 0)))
            ctl.send_raw(cycle)
            want = set(FEEDBACK_IDS)
            end = sent + round(timeout_s * 1e9)
            while want:
                left = end - time.monotonic_ns()
                if left <= 0:
                    break
                for frame in ctl.recv_raw(left / 1e9):
                    if frame[3][0] == echo:  # a late answer to an earlier SYNC does not count
                        want.discard(frame[0])
            if k >= warm:
                if want:
                    missed += 1
                    rtt[k - warm] = -1
                else:
                    rtt[k - warm] = time.monotonic_ns() - sent
    finally:
        stop.set()
        drives.join(1.0)
    ok = rtt[rtt >= 0] / 1e3
    pct = (lambda q: float(np.percentile(ok, q)) if ok.size else None)
    return {"cycles": n, "missed": missed,
            "rtt_us": {"p50": pct(50), "p99": pct(99), "max": float(ok.max()) if ok.size else None}}


def bench_hub(rate_hz: float, duration_s: float, hub_args: list[str] | None = None,
              flood: bool = False) -> dict[str, Any]:
    """The hub (its CPU per cycle, the round trip through it) and the direct floor, in one run.

    ``flood``: a third client floods :data:`FLOOD_ID` throughout the run through the hub.
    """
    a, b = socket.socketpair()
    try:
        floor = exchange(SocketLink(a), SocketLink(b), rate_hz, duration_s)
    finally:
        a.close()
        b.close()
    hub, port = rig.start_hub(*(hub_args or []))
    with hub:
        opts = {"interface": "sprayhub", "channel": rig.CHANNEL, "host": rig.LOOPBACK, "port": port}
        flooder = Flooder(port, FLOOD_ID, batch=256)
        with can.Bus(**opts) as ctl, can.Bus(**opts) as drv:
            if flood:
                flooder.start()
            marks: list[tuple[float, float | None]] = []
            mark = (lambda: marks.append((time.monotonic(), cpu_s(hub.pid))))
            try:
                via = exchange(ctl, drv, rate_hz, duration_s, on_steady=mark)  # type: ignore[arg-type]
                mark()
            finally:
                flooder.close()
    (t0, c0), (t1, c1) = marks
    cpu = None if c0 is None or c1 is None else (c1 - c0) / ((t1 - t0) * rate_hz) * 1e6
    added = {q: (via["rtt_us"][q] - floor["rtt_us"][q]
                 if via["rtt_us"][q] is not None and floor["rtt_us"][q] is not None else None)
             for q in ("p50", "p99")}
    return {"rate_hz": rate_hz, "duration_s": duration_s, "hub_cpu_us_per_cycle": cpu,
            "hub": via, "floor": floor, "added_rtt_us": added, "hub_args": hub_args or [], "flood": flood}


def main(rate_hz: float, duration_s: float, as_json: bool, emulate_bitrate: bool = False, flood: bool = False) -> int:
    result = bench_hub(rate_hz, duration_s, ["--emulate-bitrate"] if emulate_bitrate else [], flood=flood)
    if as_json:
        print(json.dumps(result))
        return 0
    f = (lambda v: "—" if v is None else f"{v:.0f}")
    h, fl, add = result["hub"]["rtt_us"], result["floor"]["rtt_us"], result["added_rtt_us"]
    print(f"hub at {rate_hz:g} Hz for {duration_s:g} s: CPU {f(result['hub_cpu_us_per_cycle'])} µs per cycle; "
          f"SYNC→2 feedbacks p50/p99 via hub {f(h['p50'])}/{f(h['p99'])} µs, direct {f(fl['p50'])}/{f(fl['p99'])} µs "
          f"(hub adds {f(add['p50'])}/{f(add['p99'])}); missed {result['hub']['missed']} via hub, "
          f"{result['floor']['missed']} direct")
    return 0
