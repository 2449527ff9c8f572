"""The compiled plain cycle alone: what a real-time controller cycle costs with only the lane between its two system calls.

``spray-hil bench hil`` measures the shipped loop. This measures what the loop's Python around the
compiled cycle costs, by leaving it out: against the real rig (attached hub + virtual drives, real
time) the real driver (:class:`~spray_hil.drivers.can_drive.CanDrivePair` on the ``sprayhub``
link) starts the drives — faults cleared, SYNC exchanges, the controller reset on their counts,
enabled — and then, for ``--duration`` seconds at ``--rate``, each period is:

    sleep to the deadline (the loop's sleep_until)
    CycleLane.step: the records received while it slept (one system call), one numba call (both
        answers decoded and checked, counts unwrapped, the compiled controller's cycle, both
        commands and SYNC encoded), the driver's books
    CycleLane.send: commands and SYNC in one write (one system call)
    the controller's output into a ring, and every 20 cycles the ring's rows in one pipe write to
        a reader process (as the flight recorder's batch is)

A cycle the lane does not take (a heartbeat came with the answers) runs on the driver's Python
path (``collect``, ``send_cycle``), as in the loop. The process's CPU (``os.times``, every thread)
is taken over the steady part of the run, beside the same run's floor (``spray_hil.bench.floor``:
the bare loop, and the bare loop with a unix round trip to an echo process, both at the rate).
Left out against the loop: the safety checks, the streaming books, the state rows, telemetry and
the flight log. Prints one JSON object. (Before the loop had the lane, this tool measured a
prototype of it: docs/performance.md "Thirteenth round".)

    python tools/bench_fused_cycle.py [--rate 1000] [--duration 20] [--config asr] [--scenario straight]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np

RING = 4096
BATCH = 20


def _steady_cpu(window: dict[str, Any]) -> float:
    a, b, n = window["first"], window["last"], window["cycles"]
    return ((b[0] - a[0]) + (b[1] - a[1])) / n * 1e6


def lane_run(rate: float, duration: float, config: str, scenario: str) -> dict[str, Any]:
    import can

    from spray_hil.config import load_config_file
    from spray_hil.controller_kernel import CompiledController
    from spray_hil.drivers.base import WheelCommand
    from spray_hil.drivers.can_drive import CanDrivePair
    from spray_hil.drivers.cycle_lane import CycleLane
    from spray_hil.errors import TimeoutError_
    from spray_hil.runtime import rig
    from spray_hil.runtime.loop_run import sleep_until
    from spray_hil.trajectories import make_trajectory

    common = ["--config", config, "--rate", str(rate)]
    with rig.hub_and_drives("realtime", ["--scenario", scenario, *common], attached=True) as (_h, _d, port):
        cfg = load_config_file(rig.config_with_hil(config, hil={"loop": {"time_mode": "realtime"}}))
        cfg = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"rate_hz": rate})})
        hil, proto = cfg.hil, cfg.hil.protocol
        period = cfg.controller.period_ns
        bus = can.Bus(interface="sprayhub", channel="can0", host="127.0.0.1", port=port)
        pair = CanDrivePair(bus, proto, owns_bus=True, heartbeat_period_ns=hil.drive_logic.heartbeat_period_ns)
        traj = make_trajectory(scenario, cfg.scenario)  # type: ignore[arg-type]
        ctrl = CompiledController(cfg, traj, traj.initial_pose)
        lane = CycleLane.for_pair(pair, ctrl)  # compiled, or loaded from numba's cache, here
        if lane is None:
            raise SystemExit("bench_fused_cycle: the compiled cycle needs numba (pip install numba)")
        out = ctrl.kernel_arrays()[4]
        ring = np.zeros((RING, out.shape[0]), np.float64)
        reader = subprocess.Popen(["cat"], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
        assert reader.stdin is not None
        pipe = reader.stdin.fileno()
        k_total, warm = int(duration * rate), int(2 * rate)
        window: dict[str, Any] = {}
        python_cycles = missed = 0
        try:
            pair.clear_fault()
            t0 = time.monotonic_ns()
            for i in range(500):  # the path warm, as the loop's warm-up
                sleep_until(t0 + i * period)
                try:
                    pair.cycle(None, 0, period // 2)
                except TimeoutError_:
                    continue
            fb = pair.cycle(None, 0, 100 * period)
            ctrl.reset(fb.counts)
            ctrl.step_flat(0, fb.counts)
            pair.enable()
            pair.send_cycle(WheelCommand(float(out[0]), float(out[1])), 1)
            start = time.monotonic_ns() - period
            last_flush = 1
            for k in range(1, k_total):
                sleep_until(start + (k + 1) * period)
                if k == warm:
                    window["first"] = os.times()
                if lane.step(k, k * period, 0.0, 0.0):
                    lane.send(k + 1)
                else:  # the driver's path, as the loop takes it (coasting on a missing answer)
                    python_cycles += 1
                    try:
                        fb = pair.collect(k, period // 2)
                        volts = ctrl.step_flat(k * period, fb.counts)
                    except TimeoutError_:
                        missed += 1
                        volts = ctrl.step_flat(k * period, None)
                    pair.send_cycle(WheelCommand(volts[0], volts[1]), k + 1)
                ring[k % RING] = out
                if k - last_flush >= BATCH:
                    a, b = last_flush % RING, k % RING
                    os.write(pipe, ring[a:b].tobytes() if b > a else ring[a:].tobytes())
                    last_flush = k
            window["last"], window["cycles"] = os.times(), k_total - 1 - warm
            pair.disable()
        finally:
            reader.stdin.close()
            reader.wait()
            pair.close()
    return {"cpu_us_per_cycle": _steady_cpu(window), "cycles": k_total, "compiled_cycles": lane.taken,
            "python_cycles": python_cycles, "missed": missed,
            # the controller really tracked: the pose error over the ring's last rows (FLAT_POSE_ERR)
            "pose_error_rms_m": float(np.sqrt(np.mean(ring[:, 5] ** 2 + ring[:, 6] ** 2)))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--config", default="asr")
    ap.add_argument("--scenario", default="straight", choices=("straight", "circle", "curve", "rows"))
    args = ap.parse_args(argv)
    if not 1 <= args.rate <= 10_000 or not 5 <= args.duration <= 3600:
        ap.error(f"--rate must be within 1..10000 Hz and --duration within 5..3600 s, got {args.rate:g}, {args.duration:g}")
    from spray_hil.bench import floor

    bare = floor.bare_loop(args.rate, min(args.duration, 10.0))
    trip = floor.round_trip(args.rate, min(args.duration, 10.0))
    lane = lane_run(args.rate, args.duration, args.config, args.scenario)
    print(json.dumps({"rate_hz": args.rate, "duration_s": args.duration, "lane": lane,
                      "floor_bare_cpu_us_per_cycle": bare.get("cpu_us_per_cycle"),
                      "floor_round_trip_cpu_us_per_cycle": trip["cpu_us_per_cycle"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
