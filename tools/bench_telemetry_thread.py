"""Telemetry's publishing thread's CPU per control cycle: a 1 kHz loop offering rows, Zenoh on loopback.

The loop thread offers one LoopState row per 1 ms period (sleeping in between, as the real-time
loop does) to a real :class:`~spray_hil.runtime.telemetry.TelemetryPublisher` (its shipped
config: loopback, no scouting, 50 Hz); the publisher's own thread decimates, encodes and puts.
Prints that thread's CPU (``/proc/self/task/<tid>/schedstat``) per loop cycle and per published
sample, and the time inside its drain step (``time.thread_time_ns``): the share of the
controller's CPU that ``spray-hil bench hil`` counts for telemetry.

    python tools/bench_telemetry_thread.py [--cycles 5000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time

from spray_hil.hil_config import TelemetryConfig
from spray_hil.runtime import telemetry
from spray_hil.state import example_state, row_of


def _thread_cpu_ns(native_id: int) -> int:
    with open(f"/proc/self/task/{native_id}/schedstat") as f:
        return int(f.read().split()[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    drained = [0, 0]
    real_drain = telemetry.TelemetryPublisher._drain

    def timed_drain(self: telemetry.TelemetryPublisher) -> None:
        cpu = time.thread_time_ns()
        real_drain(self)
        drained[0] += time.thread_time_ns() - cpu
        drained[1] += 1

    telemetry.TelemetryPublisher._drain = timed_drain  # type: ignore[method-assign]
    row = row_of(example_state(cycle=1, t_ns=1_000_000))
    per_cycle, per_sample, in_drain = [], [], []
    with telemetry.TelemetryPublisher(TelemetryConfig(), "bench-01", 1000.0) as pub:
        time.sleep(0.5)  # the session up, its thread parked
        thread = next(t for t in threading.enumerate() if t.name == "telemetry-bench-01")
        assert thread.native_id is not None
        for _ in range(args.repeat):
            published0, drained[:] = pub.stats().published, [0, 0]
            cpu0 = _thread_cpu_ns(thread.native_id)
            deadline = time.monotonic_ns()
            for _k in range(args.cycles):
                pub.offer_row(row)
                deadline += 1_000_000
                left = deadline - time.monotonic_ns()
                if left > 0:
                    time.sleep(left / 1e9)
            time.sleep(0.05)  # the last sample out
            cpu = _thread_cpu_ns(thread.native_id) - cpu0
            samples = max(pub.stats().published - published0, 1)
            per_cycle.append(cpu / args.cycles / 1e3)
            per_sample.append(cpu / samples / 1e3)
            in_drain.append(drained[0] / max(drained[1], 1) / 1e3)
            print(f"telemetry thread: {per_cycle[-1]:.1f} µs per 1 ms cycle, {per_sample[-1]:.0f} µs per published "
                  f"sample ({samples} samples), {in_drain[-1]:.0f} µs of it in the drain step")
    print(f"median: {statistics.median(per_cycle):.1f} µs per cycle, {statistics.median(per_sample):.0f} µs per "
          f"sample, {statistics.median(in_drain):.0f} µs in the drain step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
