"""The machine's floor for a real-time loop: a bare loop that only sleeps to periodic deadlines.

It wakes exactly as :class:`~spray_hil.runtime.loop.ControlLoop` does
(:func:`~spray_hil.runtime.loop.sleep_until`), under the same ``hil.realtime`` settings, and does
nothing else: its lateness and CPU per cycle are what any loop at that rate pays on this machine
at this moment. ``spray-hil bench hil`` runs it in the same invocation as the rig and reports
the rig beside it. ``python -m spray_hil.bench.floor --rate HZ --duration S [--config C]`` prints
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from spray_hil.config import resolve_config
from spray_hil.errors import SprayHilError
from spray_hil.runtime.loop import sleep_until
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
        "cpu_us_per_cycle": cpu_ns / n / 1e3,
    }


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
    result = bare_loop(args.rate, args.duration, cfg.hil.loop.spin_us * 1000)
    result["realtime"] = report.as_dict()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
