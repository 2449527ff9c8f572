"""Speed of one offline simulation: the compiled loop against the Python loop, with a floor.

Usage: .venv/bin/python tools/bench_offline_kernel.py [--config asr] [--duration 20] [--repeats 5]

The bench of ``spray-hil bench sim`` (straight line, ssmc, 1 kHz) timed three ways in
one run, median of ``--repeats``: :func:`spray_hil.simulator.simulate` with the
compiled kernel (what callers get), the kernel's loop alone
(:func:`spray_hil.offline_kernel.run_offline`, no path errors or metrics), and the
Python loop (``kernel=False``). The floor is a bare Python loop of the same number
of cycles doing one float update, measured in the same run: a shared machine's
noise shows in it too. Reports, never asserts.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from spray_hil import offline_kernel
from spray_hil.config import resolve_config
from spray_hil.controller import TrackingController
from spray_hil.plant import RobotPlant
from spray_hil.bench.sim import BENCH_SCENARIO, bench_config
from spray_hil.simulator import cycles_for, simulate
from spray_hil.trajectories import make_trajectory


def _floor(n: int) -> None:
    acc = 0.0
    for k in range(n):
        acc = acc * 0.5 + k


def _kernel_only(cfg, duration_s: float) -> None:  # type: ignore[no-untyped-def]
    traj = make_trajectory(BENCH_SCENARIO, cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for(BENCH_SCENARIO), traj.initial_pose, cfg.controller.period_ns * 1e-9, jit=True)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    offline_kernel.run_offline(ctrl, plant, traj, cycles_for(cfg, duration_s))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="asr")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = bench_config(resolve_config(args.config))
    n = cycles_for(cfg, args.duration)
    t0 = time.perf_counter()
    simulate(cfg, BENCH_SCENARIO, 0.05)  # compile (or load the cache) out of the timing
    build_s = time.perf_counter() - t0
    cases = {
        "simulate (kernel)": lambda: simulate(cfg, BENCH_SCENARIO, args.duration),
        "kernel loop only": lambda: _kernel_only(cfg, args.duration),
        "simulate (Python loop)": lambda: simulate(cfg, BENCH_SCENARIO, args.duration, kernel=False),
        "floor: bare Python loop": lambda: _floor(n),
    }
    walls: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, fn in cases.items():  # interleaved, so machine noise hits every case alike
            t = time.perf_counter()
            fn()
            walls[name].append(time.perf_counter() - t)
    out = {"config": args.config, "rate_hz": cfg.controller.rate_hz, "cycles": n, "duration_s": args.duration,
           "first_call_s": round(build_s, 3), "cases": {}}
    for name, w in walls.items():
        med = statistics.median(w)
        out["cases"][name] = {"median_s": round(med, 4), "min_s": round(min(w), 4), "us_per_cycle": round(med / n * 1e6, 3),
                              "x_real_time": round(args.duration / med, 1)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
