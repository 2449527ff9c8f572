"""Loop-side cost of the flight recorder: µs per log_state / log_frame, and process CPU per cycle.

A 1 kHz loop (absolute deadlines) logging one state and 5 frames per cycle,
as the controller does. Prints one JSON object: median/p99 µs per call, the
CPU of this process per cycle from the OS (utime + stime, every thread, the
recorder's own thread included when it has one) and of the recorder process
when there is one. Run it against another checkout with PYTHONPATH to compare
(see docs/records.md). Timings are reported, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

from spray_hil.frames import CanFrame
from spray_hil.runtime.recorder import FlightRecorder, RecorderStats
from spray_hil.sinks import NullSink
from spray_hil.state import example_state


class NullRecorder(NullSink):
    def close(self) -> None:
        pass

    def stats(self) -> RecorderStats:
        return RecorderStats({}, {}, 0, 0, None)


def _pct(values: list[int], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))] / 1000.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--no-recorder", action="store_true", help="the same loop into a NullSink (the floor)")
    args = ap.parse_args()
    period_ns = int(1e9 / args.rate)
    n = int(args.seconds * args.rate)
    frames = [CanFrame(0x100 + i, bytes(range(8)), timestamp_ns=1) for i in range(5)]
    state_ns: list[int] = []
    frame_ns: list[int] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = NullRecorder() if args.no_recorder else FlightRecorder(path, config_json={"bench": True}, dbc_text=None)
        time.sleep(1.0)  # let a recorder process start before measuring
        cpu0 = os.times()
        t0 = time.monotonic_ns()
        for k in range(n):
            for i, f in enumerate(frames):
                a = time.perf_counter_ns()
                rec.log_frame("tx" if i < 3 else "rx", f)
                frame_ns.append(time.perf_counter_ns() - a)
            state = example_state(cycle=k, t_ns=k * period_ns)
            a = time.perf_counter_ns()
            rec.log_state(state)
            state_ns.append(time.perf_counter_ns() - a)
            left = t0 + (k + 1) * period_ns - time.monotonic_ns()
            if left > 0:
                time.sleep(left / 1e9)
        cpu1 = os.times()
        wall_s = (time.monotonic_ns() - t0) / 1e9
        rec.close()
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        size = path.stat().st_size if path.exists() else 0
    cpu_us = ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) * 1e6 / n
    print(json.dumps({
        "cycles": n, "rate_hz": args.rate, "achieved_hz": round(n / wall_s, 1),
        "log_state_us": {"p50": _pct(state_ns, 0.5), "p99": _pct(state_ns, 0.99),
                         "mean": round(statistics.fmean(state_ns) / 1000, 2)},
        "log_frame_us": {"p50": _pct(frame_ns, 0.5), "p99": _pct(frame_ns, 0.99),
                         "mean": round(statistics.fmean(frame_ns) / 1000, 2)},
        "controller_process_cpu_us_per_cycle": round(cpu_us, 1),
        "recorder_process_cpu_us_per_cycle": round(
            (children.ru_utime + children.ru_stime) * 1e6 / n, 1),
        "dropped": rec.stats().dropped, "written": rec.stats().written, "mcap_bytes": size,
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
