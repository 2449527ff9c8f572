"""The real-time period's CPU by step: ``spray-hil run`` against the rig, each loop step timed without a profiler.

Starts the attached hub + virtual drives (real time), runs the controller in this process with
:class:`~spray_hil.runtime.loop.ControlLoop`'s steps wrapped in ``time.thread_time_ns`` (the loop
thread's CPU) and ``time.monotonic_ns``, and prints per step its CPU and wall time per cycle. A
wrapper costs about 1.5 µs here (a ``thread_time_ns`` read is ≈ 0.7 µs on this VM), so read the
steps against each other and the unwrapped total from ``spray-hil bench hil``. ``_sleep_until``'s
CPU is the wake-up's; ``_lane_period`` is the compiled plain cycle with the checks, books and sends
around it (its ``lane.*`` parts and ``_record`` inside it). It also splits the process's CPU over
the periods (every thread) into user and system time (``os.times``): the system share is the
kernel's work charged to this process — its system calls, and waking the drives' process with
each write. ``tools/profile_cycle.py`` ranks functions (cProfile) instead.

    python tools/profile_phases.py [--rate 1000] [--duration 20] [--scenario straight]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

STEPS = ("_period", "_sleep_until", "_collect", "_check_drives", "_control", "_catch_up_to_send", "_send", "_lane_period",
         "_record")
#: the compiled plain cycle's parts (drivers/cycle_lane.py), inside _lane_period
LANE_STEPS = ("step", "feedback", "output", "send")


def _times_kept(real: Callable[..., Any], window: dict[str, Any]) -> Callable[..., Any]:
    """``real`` (the period), keeping ``os.times()`` at its first call and every 1 000th after (and their count)."""
    def period(self: Any, *args: Any, **kwargs: Any) -> Any:
        n = window["calls"] = window["calls"] + 1
        if n == 1:
            window["first"] = os.times()
        elif n % 1000 == 1:
            window["last"], window["periods"] = os.times(), n - 1
        return real(self, *args, **kwargs)
    return period


def _timed(real: Callable[..., Any], totals: list[int]) -> Callable[..., Any]:
    def step(self: Any, *args: Any, **kwargs: Any) -> Any:
        cpu, wall = time.thread_time_ns(), time.monotonic_ns()
        try:
            return real(self, *args, **kwargs)
        finally:
            totals[0] += time.thread_time_ns() - cpu
            totals[1] += 1
            totals[2] += time.monotonic_ns() - wall
    return step


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="asr")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scenario", default="straight", choices=("straight", "circle", "curve", "rows"))
    args = ap.parse_args(argv)

    from spray_hil.cli import main as cli_main
    from spray_hil.runtime import rig
    from spray_hil.runtime.loop import ControlLoop

    from spray_hil.drivers.cycle_lane import CycleLane

    totals: dict[str, list[int]] = {name: [0, 0, 0] for name in (*STEPS, *(f"lane.{n}" for n in LANE_STEPS))}
    for name in STEPS:
        setattr(ControlLoop, name, _timed(getattr(ControlLoop, name), totals[name]))
    for name in LANE_STEPS:
        setattr(CycleLane, name, _timed(getattr(CycleLane, name), totals[f"lane.{name}"]))
    window: dict[str, Any] = {"calls": 0}
    ControlLoop._period = _times_kept(ControlLoop._period, window)  # type: ignore[method-assign]
    out = Path(tempfile.mkdtemp(prefix="spray-hil-phases-"))
    common = ["--config", args.config, "--rate", str(args.rate)]
    with rig.hub_and_drives("realtime", ["--scenario", args.scenario, *common], attached=True) as (_hub, _drives, port):
        run_argv = ["run", "--json", "--scenario", args.scenario, *common, "--duration", str(args.duration), "--log", str(out / "p.mcap"),
                    "--telemetry-port", str(rig.free_port()), *rig.bus_args(port, "realtime")]
        buf = io.StringIO()
        with redirect_stdout(buf), contextlib.suppress(SystemExit):  # the CLI exits with the run's code
            cli_main(run_argv)
    timing = rig.last_json(buf.getvalue()).get("timing", {})
    cycles = max(int(timing.get("cycles") or 1), 1)
    print(f"{cycles} cycles at {args.rate:g} Hz; the loop's process CPU {timing.get('cpu_us_per_cycle', float('nan')):.1f} "
          f"µs/cycle; overruns {timing.get('overruns')}, missed feedback {timing.get('missed_feedback')}")
    print(f"{'step':20} {'CPU µs/cycle':>12} {'wall µs/cycle':>13} {'calls/cycle':>11}")
    for name in totals:
        cpu, calls, wall = totals[name]
        print(f"{name:20} {cpu / cycles / 1e3:12.1f} {wall / cycles / 1e3:13.1f} {calls / cycles:11.2f}")
    if "last" in window:
        first, last, periods = window["first"], window["last"], window["periods"]
        user, system = ((last[i] - first[i]) / periods * 1e6 for i in (0, 1))
        print(f"the process over {periods} periods (every thread): user {user:.1f} µs, system {system:.1f} µs a period")
    return 0


if __name__ == "__main__":
    sys.exit(main())
