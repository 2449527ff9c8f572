"""The controller's Python per control cycle, without the kernel: the real loop against in-process drives.

``spray-hil bench hil`` reads the controller's CPU from the OS, which includes every wake-up
and socket call (on this machine about 130 µs a cycle) and varies with the machine's load.
This harness isolates the rest — the interpreter's work of one cycle: encode commands and
SYNC, decode feedback, the controller step, the state for the sinks, metrics — by running the
real :class:`~spray_hil.runtime.loop.ControlLoop` in lockstep with the real
:class:`~spray_hil.drivers.can_drive.CanDrivePair` on a crosswired pair of in-process raw-frame
buses: the controller's ``send_raw`` hands the frames straight to the real
:class:`~spray_hil.virtual_bus.drive_sim.VirtualDrives` (same thread), whose answers wait for the
controller's ``recv_raw``. The drives' share is measured around their call and subtracted.
Recorder (its own process, fed through its pipe) and telemetry (Zenoh on loopback) as in a run.

    python tools/bench_loop_python.py [--cycles 20000] [--repeat 5] [--no-sinks] [--sleep-us 0] [--json]

Prints, per repetition and as the median, the loop thread's CPU per cycle minus the drives' (µs),
beside a floor measured in the same run (a bare Python loop of the same number of iterations
that does one function call and one list append per cycle).

``--sleep-us N``: each cycle ends with a sleep of N µs, as a real-time cycle does (the same work,
in one process, nothing else of ours running while it sleeps). The sleeps' own CPU — N µs sleeps
alone, as many, measured in the same repetition — is subtracted: what is left is the cycle's Python
after a sleep, beside the same Python hot (``--sleep-us 0``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can

from spray_hil.config import Config, load_config_file
from spray_hil.frames import RawFrame
from spray_hil.runtime.rig import config_with_hil


WARM_CYCLES = 200


class _End(can.BusABC):
    """One end of a crosswired in-process raw-frame link (python-can bus with the fast path)."""

    def __init__(self, name: str) -> None:
        self.channel_info = name
        self.peer: _End | None = None
        self.inbox: deque[RawFrame] = deque()
        self.on_receive: Any = None  # called with the batch instead of queueing (the drives' end)
        self.on_tick: Any = None  # the drives' timers, served when the other end finds nothing to read
        self.serve_ns = 0
        super().__init__(channel=name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_raw([(msg.arbitration_id, bytes(msg.data))])

    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None:
        peer = self.peer
        assert peer is not None
        now = time.monotonic_ns()
        batch = [(can_id, len(data), now, data.ljust(8, b"\0")) for can_id, data in frames]
        if peer.on_receive is not None:
            t0 = time.thread_time_ns()
            peer.on_receive(batch, now)
            peer.serve_ns += time.thread_time_ns() - t0
        else:
            peer.inbox.extend(batch)

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        peer = self.peer
        if not self.inbox and peer is not None and peer.on_tick is not None:
            # nothing waiting: the drives' timers (heartbeats at start-up) take their turn
            t0 = time.thread_time_ns()
            peer.on_tick(time.monotonic_ns())
            peer.serve_ns += time.thread_time_ns() - t0
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self.inbox:
            return None, False
        can_id, dlc, ts, data = self.inbox.popleft()
        return can.Message(arbitration_id=can_id, data=data[:dlc], is_extended_id=False, timestamp=ts / 1e9), False

    def shutdown(self) -> None:
        super().shutdown()


def _config(tmp: Path) -> Config:
    return load_config_file(config_with_hil("asr", out_dir=tmp, hil={"loop": {
        "time_mode": "lockstep", "startup_timeout_s": 1.0, "lockstep_feedback_timeout_s": 1.0}}))


def run_once(cycles: int, sinks: bool, tmp: Path, sleep_s: float = 0.0) -> dict[str, float]:
    from spray_hil.drivers.can_drive import CanDrivePair
    from spray_hil.runtime.loop import ControlLoop
    from spray_hil.virtual_bus.drive_sim import VirtualDrives

    tmp.mkdir(parents=True, exist_ok=True)
    cfg = _config(tmp)
    hil = cfg.hil
    rate = cfg.controller.rate_hz
    ctrl_end, drive_end = _End("controller"), _End("drives")
    ctrl_end.peer, drive_end.peer = drive_end, ctrl_end
    drives = VirtualDrives(drive_end, cfg, "straight", hil.protocol, hil.drive_logic, "lockstep")
    drive_end.on_receive = drives.serve_raw_batch
    drive_end.on_tick = drives.housekeeping_if_due
    recorder = telemetry = None
    tap = raw_tap = None
    if sinks:
        from spray_hil.runtime.recorder import FlightRecorder

        # real time base, as in a run: the loop itself runs in lockstep only to skip the waits
        recorder = FlightRecorder(tmp / "bench.mcap", config_json={"bench": True}, dbc_text=None)
        tap, raw_tap = recorder.log_frame, recorder.log_raw_frames  # as spray-hil run taps it
    pair = CanDrivePair(ctrl_end, hil.protocol, on_frame=tap, on_frames=raw_tap, owns_bus=True)
    marks: dict[int, tuple[int, int]] = {}
    warm, last = WARM_CYCLES, WARM_CYCLES + cycles

    def on_cycle(k: int, _out: object) -> None:
        if k == warm or k == last:  # start-up (heartbeat waits, first calls) is left out
            marks[k] = (time.thread_time_ns(), drive_end.serve_ns)
        if sleep_s:
            time.sleep(sleep_s)

    loop = ControlLoop(cfg, hil, "straight", pair, duration_s=(last + 1) / rate, telemetry=telemetry,
                       recorder=recorder, install_signal_handlers=False, on_cycle=on_cycle)
    try:
        loop.run()
    finally:
        pair.close()
        drives.close()
        drive_end.shutdown()
        if recorder is not None:
            recorder.close()
    (t0, d0), (t1, d1) = marks[warm], marks[last]
    return {"controller_us": ((t1 - t0) - (d1 - d0)) / cycles / 1e3, "drives_us": (d1 - d0) / cycles / 1e3}


def sleeps_once(cycles: int, sleep_s: float) -> float:
    """CPU per ``time.sleep(sleep_s)`` alone (µs): the wake-ups' share, subtracted with ``--sleep-us``."""
    t0 = time.thread_time_ns()
    for _ in range(cycles):
        time.sleep(sleep_s)
    return (time.thread_time_ns() - t0) / cycles / 1e3


def floor_once(cycles: int) -> float:
    sink: list[int] = []

    def work(k: int) -> int:
        return k + 1

    t0 = time.thread_time_ns()
    for k in range(cycles):
        sink.append(work(k))
    return (time.thread_time_ns() - t0) / cycles / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-sinks", action="store_true", help="without the flight recorder")
    ap.add_argument("--sleep-us", type=float, default=0.0, help="sleep this long at the end of each cycle")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cycles < 100 or args.repeat < 1:
        ap.error("--cycles must be >= 100 and --repeat >= 1")
    if not 0 <= args.sleep_us <= 100_000:
        ap.error(f"--sleep-us must be within 0..100000, got {args.sleep_us:g}")
    sleep_s = args.sleep_us / 1e6
    rows = []
    with tempfile.TemporaryDirectory(prefix="spray-hil-loopbench-") as tmp:
        for i in range(args.repeat):
            r = run_once(args.cycles, not args.no_sinks, Path(tmp) / str(i), sleep_s)
            if sleep_s:
                r["sleeps_us"] = sleeps_once(args.cycles, sleep_s)
                r["controller_us"] -= r["sleeps_us"]
            r["floor_us"] = floor_once(args.cycles)
            rows.append(r)
            if not args.json:
                print(f"run {i}: controller {r['controller_us']:.1f} µs/cycle, drives {r['drives_us']:.1f}, "
                      f"floor {r['floor_us']:.3f}", file=sys.stderr)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    out = {"cycles": args.cycles, "repeat": args.repeat, "sinks": not args.no_sinks, "sleep_us": args.sleep_us,
           "median": med, "runs": rows}
    print(json.dumps(out) if args.json else f"median: controller {med['controller_us']:.1f} µs/cycle of Python, "
          f"drives {med['drives_us']:.1f}, floor {med['floor_us']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
