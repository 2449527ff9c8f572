"""What one deadline wake-up costs this machine, by the way a Python loop can sleep.

The real-time loop sleeps once a period (``spray_hil.runtime.loop_run.sleep_until``, on
``time.sleep``); ``tools/profile_phases.py`` charges that sleep ≈ 35–40 µs of CPU a period. This
asks whether another primitive wakes for less: ``time.sleep`` to the deadline, ``select.select``
with the same timeout, and ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through ctypes,
interleaved, each a loop of absolute deadlines that does nothing else. Prints per primitive and
repetition the process's CPU per wake-up and the lateness p50/p99 (µs). Run as is: the process's
normal scheduler (the rig's loop runs under SCHED_FIFO where permitted, which removes the timer
slack from the lateness, not the wake-up's CPU).

    python tools/bench_wake.py [--rate 1000] [--cycles 3000] [--repeat 2]
"""

from __future__ import annotations

import argparse
import ctypes
import select
import sys
import time
from collections.abc import Callable

CLOCK_MONOTONIC, TIMER_ABSTIME = 1, 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _sleepers() -> dict[str, Callable[[int], None]]:
    def by_sleep(deadline_ns: int) -> None:
        left = deadline_ns - time.monotonic_ns()
        if left > 0:
            time.sleep(left / 1e9)

    def by_select(deadline_ns: int) -> None:
        left = deadline_ns - time.monotonic_ns()
        if left > 0:
            select.select([], [], [], left / 1e9)

    libc = ctypes.CDLL(None, use_errno=True)
    ts = _Timespec()
    nanosleep, ref = libc.clock_nanosleep, ctypes.byref(ts)

    def by_clock_nanosleep(deadline_ns: int) -> None:
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ref, None)

    return {"time.sleep": by_sleep, "select": by_select, "clock_nanosleep": by_clock_nanosleep}


def measure(sleeper: Callable[[int], None], period_ns: int, cycles: int) -> tuple[float, float, float]:
    """(CPU µs per wake-up, lateness p50 µs, p99 µs) of ``cycles`` wake-ups at ``period_ns``."""
    late: list[int] = []
    t0, cpu0 = time.monotonic_ns(), time.process_time_ns()
    for k in range(1, cycles + 1):
        deadline = t0 + k * period_ns
        sleeper(deadline)
        late.append(time.monotonic_ns() - deadline)
    cpu = time.process_time_ns() - cpu0
    late.sort()
    return cpu / cycles / 1e3, late[cycles // 2] / 1e3, late[min(cycles - 1, int(cycles * 0.99))] / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="wake-ups per second (default 1000)")
    ap.add_argument("--cycles", type=int, default=3000, help="wake-ups per measurement (default 3000)")
    ap.add_argument("--repeat", type=int, default=2, help="interleaved repetitions (default 2)")
    args = ap.parse_args(argv)
    if args.rate <= 0 or args.cycles < 10 or args.repeat < 1:
        ap.error("--rate must be > 0, --cycles >= 10, --repeat >= 1")
    period_ns = round(1e9 / args.rate)
    for r in range(args.repeat):
        for name, sleeper in _sleepers().items():
            cpu, p50, p99 = measure(sleeper, period_ns, args.cycles)
            print(f"run {r}: {name:16} CPU {cpu:6.1f} µs a wake-up, late p50 {p50:6.1f} / p99 {p99:7.1f} µs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
