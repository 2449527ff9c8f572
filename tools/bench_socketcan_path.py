"""The controller's CPU per cycle on SocketCAN: python-can's message path against the raw-frame path.

What the robot runs (``transport.interface: socketcan``) cannot be measured on a kernel without
SocketCAN, so both paths run on a stand-in socket: one end of an ``AF_UNIX``/``SOCK_SEQPACKET``
pair, which carries one frame per datagram and stamps it (``SO_TIMESTAMPNS``) as a CAN_RAW socket
does. python-can's ``SocketcanBus.__init__`` runs unchanged but for creating and binding the
socket. The drives (:class:`~spray_hil.virtual_bus.drive_sim.VirtualDrives`, lockstep, always on
the raw path) run in a child process on the other end; this process runs the real
:class:`~spray_hil.runtime.loop.ControlLoop` in lockstep on a
:class:`~spray_hil.drivers.can_drive.CanDrivePair` over

* ``message``: python-can's ``SocketcanBus`` (a ``can.Message`` per frame, ``select`` before each
  send and receive: the path before ``drivers/socketcan_raw.py``), or
* ``raw``: :class:`~spray_hil.drivers.socketcan_raw.SocketcanRawBus` (what ``open_bus`` now gives),

and reads the loop thread's CPU per cycle (``time.thread_time_ns``, start-up left out; ``--time-mode
realtime``: the loop at ``--rate`` with the shipped real-time settings, the drives in real time), the two
interleaved ``--repeat`` times. The floor, measured in the same run: a bare round trip of one
16-byte frame each way on the same kind of socket (the caller's CPU per round trip). Everything
counts twice the kernel's work of a real CAN socket's, and none of a CAN controller's.

    python tools/bench_socketcan_path.py [--cycles 5000] [--repeat 5] [--time-mode lockstep|realtime] [--rate 1000] [--json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

WARM_CYCLES = 200


def _stand_in(sock: socket.socket) -> None:
    """The next python-can SocketcanBus created in this process gets ``sock`` (not bound: no CAN device)."""
    from can.interfaces.socketcan import socketcan as pc_socketcan

    pc_socketcan.create_socket = lambda: sock
    pc_socketcan.bind_socket = lambda s, channel="can0": None
    pc_socketcan.log.disabled = True  # the CAN-only options it cannot set on the stand-in


def _config(tmp: Path, time_mode: str, rate_hz: float) -> Any:
    from spray_hil.config import load_config_file, with_overrides
    from spray_hil.runtime.rig import config_with_hil

    cfg = load_config_file(config_with_hil("asr", out_dir=tmp, hil={"loop": {
        "time_mode": time_mode, "startup_timeout_s": 2.0, "lockstep_feedback_timeout_s": 2.0}}))
    return with_overrides(cfg, {"controller": {"rate_hz": rate_hz}}, "bench_socketcan_path")


def _drives(sock: socket.socket, tmp: str, time_mode: str, rate_hz: float) -> None:
    from spray_hil.drivers.socketcan_raw import SocketcanRawBus
    from spray_hil.errors import BusError
    from spray_hil.virtual_bus.drive_sim import VirtualDrives

    _stand_in(sock)
    cfg = _config(Path(tmp), time_mode, rate_hz)
    drives = VirtualDrives(SocketcanRawBus(channel="can0"), cfg, "straight", cfg.hil.protocol, cfg.hil.drive_logic,
                           time_mode)
    try:
        drives.serve()
    except BusError:
        return  # the controller's end closed the stand-in socket: the run is over


def run_once(path: str, cycles: int, tmp: Path, time_mode: str = "lockstep", rate_hz: float = 1000.0) -> float:
    """The controller thread's CPU per cycle (µs) on ``path`` ("message" or "raw")."""
    from can.interfaces.socketcan.socketcan import SocketcanBus

    from spray_hil.drivers.can_drive import CanDrivePair
    from spray_hil.drivers.socketcan_raw import SocketcanRawBus
    from spray_hil.runtime.loop import ControlLoop

    cfg = _config(tmp, time_mode, rate_hz)
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    child = multiprocessing.get_context("fork").Process(target=_drives, args=(theirs, str(tmp), time_mode, rate_hz),
                                                        daemon=True)
    child.start()
    theirs.close()
    _stand_in(mine)
    bus = SocketcanBus(channel="can0") if path == "message" else SocketcanRawBus(channel="can0")
    pair = CanDrivePair(bus, cfg.hil.protocol, owns_bus=True)
    marks: dict[int, int] = {}
    last = WARM_CYCLES + cycles

    def on_cycle(k: int, _out: object) -> None:
        if k in (WARM_CYCLES, last):
            marks[k] = time.thread_time_ns()

    loop = ControlLoop(cfg, cfg.hil, "straight", pair, duration_s=(last + 1) / cfg.controller.rate_hz,
                       install_signal_handlers=False, on_cycle=on_cycle)
    try:
        loop.run()
    finally:
        pair.close()
        child.join(10)
        if child.is_alive():
            child.kill()
    return (marks[last] - marks[WARM_CYCLES]) / cycles / 1e3


def _echo(sock: socket.socket) -> None:
    while data := sock.recv(64):
        sock.send(data)


def floor_once(cycles: int) -> float:
    """The caller's CPU per bare round trip of one 16-byte frame each way on a SEQPACKET pair (µs)."""
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    child = multiprocessing.get_context("fork").Process(target=_echo, args=(theirs,), daemon=True)
    child.start()
    theirs.close()
    frame = bytes(16)
    for _ in range(WARM_CYCLES):
        mine.send(frame)
        mine.recv(64)
    t0 = time.thread_time_ns()
    for _ in range(cycles):
        mine.send(frame)
        mine.recv(64)
    cpu = time.thread_time_ns() - t0
    mine.close()
    child.join(5)
    return cpu / cycles / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--time-mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="realtime: the loop at --rate, the drives in real time (the answers wait in the socket)")
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate (Hz)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cycles < 1 or args.repeat < 1:
        print("bench_socketcan_path: --cycles and --repeat must be at least 1", file=sys.stderr)
        return 2
    runs: dict[str, list[float]] = {"message": [], "raw": [], "floor": []}
    with tempfile.TemporaryDirectory(prefix="spray-hil-socketcan-") as tmp:
        for i in range(args.repeat):
            for path in ("message", "raw"):
                runs[path].append(run_once(path, args.cycles, Path(tmp) / f"{path}-{i}", args.time_mode, args.rate))
            runs["floor"].append(floor_once(args.cycles))
            if not args.json:
                print(f"run {i}: message path {runs['message'][-1]:.1f} µs/cycle, raw path {runs['raw'][-1]:.1f}, "
                      f"floor (one bare round trip) {runs['floor'][-1]:.1f}")
    med = {k: statistics.median(v) for k, v in runs.items()}
    result = {"cycles": args.cycles, "repeat": args.repeat, "time_mode": args.time_mode, "rate_hz": args.rate,
              "cpu_us_per_cycle": runs,
              "median_us": med, "raw_over_message": med["raw"] / med["message"], "pid": os.getpid()}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"median: message path {med['message']:.1f} µs/cycle, raw path {med['raw']:.1f} "
              f"({result['raw_over_message']:.2f} ×), floor {med['floor']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
