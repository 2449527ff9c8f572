"""The loop's books per cycle, hot: CycleBooks.flush (metrics, trace window, histograms) and the state row.

Feeds the real controller's flat outputs on the real trajectory into
:class:`~spray_hil.runtime.cycle_books.CycleBooks` (no sinks, no bus) and times ``flush`` of
``ACCOUNT_BATCH`` rows at a time, and the row itself, with ``time.thread_time_ns``; prints µs per
cycle for each repetition, beside a floor measured in the same run (a bare Python loop of as
many iterations, one call and one append each).

    python tools/bench_books.py [--scenario straight|circle|curve|rows] [--cycles 4000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="straight", choices=("straight", "circle", "curve", "rows"))
    ap.add_argument("--cycles", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    if args.cycles < 16 or args.repeat < 1:
        ap.error("--cycles must be >= 16 and --repeat >= 1")

    from spray_hil.config import load_config_file
    from spray_hil.controller_kernel import flat_step, make_controller
    from spray_hil.drivers.base import WheelFeedback
    from spray_hil.protocol import DriveState
    from spray_hil.runtime.cycle_books import ACCOUNT_BATCH, CycleBooks
    from spray_hil.runtime.rig import config_with_hil
    from spray_hil.sinks import SinkFanout
    from spray_hil.trajectories import make_trajectory

    cfg = load_config_file(config_with_hil("asr", {}, Path(tempfile.mkdtemp(prefix="spray-hil-books-"))))
    traj = make_trajectory(args.scenario, cfg.scenario)
    step = flat_step(make_controller(cfg, traj, traj.initial_pose))
    period = cfg.controller.period_ns
    fb = WheelFeedback(cycle=0, counts=(0, 0), raw_counts=(0, 0), current_a=(0.1, -0.2),
                       drive_state=(DriveState.ENABLED, DriveState.ENABLED), fault_flags=(0, 0), sync_sent_ns=0,
                       received_ns=0, cmd_fresh=(True, True))
    outs = [list(step(k * period, (3 * k, 2 * k))) for k in range(args.cycles)]
    books = CycleBooks(cfg, args.scenario, traj, args.cycles, SinkFanout())
    rows = [books._row(k, k * period, outs[k], fb, 1000 + k, 2000, 3000, 0) for k in range(args.cycles)]
    n = args.cycles - args.cycles % ACCOUNT_BATCH
    print(f"{args.scenario}, {n} cycles booked {ACCOUNT_BATCH} at a time")
    for rep in range(args.repeat):
        flush_ns = 0
        for start in range(0, n, ACCOUNT_BATCH):
            books._pending[:] = rows[start:start + ACCOUNT_BATCH]
            c = time.thread_time_ns()
            books.flush()
            flush_ns += time.thread_time_ns() - c
        c = time.thread_time_ns()
        for k in range(n):
            books._row(k, k * period, outs[k], fb, 1000 + k, 2000, 3000, 0)
        row_ns = time.thread_time_ns() - c
        sink: list[int] = []
        c = time.thread_time_ns()
        for k in range(n):
            sink.append(abs(k))
        floor_ns = time.thread_time_ns() - c
        print(f"run {rep}: flush {flush_ns / n / 1e3:.2f} µs/cycle, row {row_ns / n / 1e3:.2f} µs/cycle, "
              f"floor {floor_ns / n / 1e3:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
