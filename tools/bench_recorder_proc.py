"""The flight recorder's CPU per cycle, both sides: the recorder process (from /proc) and the loop side.

Feeds N cycles of realistic records (one LoopState with changing floats and the cycle's 5 CAN
frames: SYNC, two commands, two feedbacks) through the real :class:`FlightRecorder` and its
recorder process, paced at ``--rate`` with absolute deadlines as the control loop is. The recorder
process's CPU (utime + stime from /proc/PID/stat) is read over the steady part only (after its
start-up, before close), so imports and the file's header do not count. The loop side is timed
with ``time.thread_time_ns`` around the ``log_*`` calls. ``--repeat`` runs the whole thing again
and reports medians. ``--in-process`` times the
decode + write path alone (McapRecordWriter into memory, ``time.process_time``).
Timings are reported, never asserted (docs/performance.md "Recorder").
"""

from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

from spray_hil.bench.procfs import cpu_s
from spray_hil.frames import CanFrame
from spray_hil.runtime.logread import read_log
from spray_hil.runtime.recorder import FlightRecorder
from spray_hil.state import SCHEMA_VERSION, LoopState, WheelState


def realistic_state(rng: random.Random, k: int, period_ns: int) -> LoopState:
    """A state whose floats have all their digits, as a real run's do (repr length matters)."""
    t_s = k * period_ns * 1e-9

    def wheel(sign: float) -> WheelState:
        return WheelState(
            motor_angle_rad=330.0 * t_s * sign + rng.gauss(0, 1e-3), wheel_angle_rad=10.0 * t_s * sign,
            motor_speed_rad_s=330.0 * sign + rng.gauss(0, 0.5), wheel_speed_rad_s=10.0 * sign + rng.gauss(0, 0.02),
            desired_motor_angle_rad=330.0 * t_s * sign + 0.01, error_rad=rng.gauss(0, 0.01),
            error_rate_rad_s=rng.gauss(0, 0.2), error_accel_rad_s2=rng.gauss(0, 3.0), sliding_s=rng.gauss(0, 0.1),
            voltage_v=22.5 * sign + rng.gauss(0, 0.3), current_a=1.4 + rng.gauss(0, 0.05),
            drive_state="enabled", fault_flags=0)

    return LoopState(
        schema_version=SCHEMA_VERSION, robot="asr-01", t_ns=k * period_ns, cycle=k, controller="ssmc",
        scenario="straight", ref_x_m=0.5 * t_s, ref_y_m=1.0, ref_theta_rad=0.0,
        x_m=0.5 * t_s - rng.random() * 0.01, y_m=0.98 + rng.random() * 0.01, theta_rad=0.05 * rng.random(),
        err_x_m=rng.gauss(0, 0.01), err_y_m=rng.gauss(0, 0.01), err_theta_rad=rng.gauss(0, 0.05),
        position_error_m=math.hypot(0.01, rng.random() * 0.02), left=wheel(1.0), right=wheel(1.0),
        period_ns=period_ns, jitter_ns=rng.randrange(-2000, 50_000), latency_ns=rng.randrange(100_000, 900_000),
        compute_ns=rng.randrange(30_000, 90_000), overruns=0, safe_state=False, fault="")


def cycle_frames(k: int, t_ns: int) -> list[tuple[str, CanFrame]]:
    counter = (k & 0xFFF).to_bytes(2, "little")
    return [
        ("tx", CanFrame(0x080, bytes([k & 0xFF]), timestamp_ns=t_ns)),
        ("tx", CanFrame(0x201, b"\x10\x27" + counter + b"\x00\x5a\x11", timestamp_ns=t_ns + 5_000)),
        ("tx", CanFrame(0x202, b"\xf0\xd8" + counter + b"\x00\x5a\x22", timestamp_ns=t_ns + 6_000)),
        ("rx", CanFrame(0x181, (k * 97).to_bytes(4, "little", signed=True) + b"\x40\x01\x02" + bytes([k & 0xFF]),
                        timestamp_ns=t_ns + 300_000)),
        ("rx", CanFrame(0x182, (-k * 97).to_bytes(4, "little", signed=True) + b"\x40\x01\x02" + bytes([k & 0xFF]),
                        timestamp_ns=t_ns + 310_000)),
    ]


def one_run(args: argparse.Namespace, tmp: Path, index: int) -> dict[str, float]:
    rng = random.Random(index)
    period_ns = int(1e9 / args.rate)
    n = int(args.seconds * args.rate)
    warm = int(min(1.0, args.seconds / 4) * args.rate)
    path = tmp / f"bench-{index}.mcap"
    kw: dict[str, object] = {}
    if args.compression:
        kw["compression"] = args.compression
    if args.chunk_kib:
        kw["chunk_size"] = args.chunk_kib * 1024
    # precomputed: the harness must not compete with the recorder for the other core more than the loop
    states = [realistic_state(rng, k, period_ns) for k in range(n)]
    frames = [cycle_frames(k, 1_700_000_000_000_000_000 + k * period_ns) for k in range(n)]
    loop_ns = 0
    with FlightRecorder(path, config_json={"bench": True}, dbc_text="VERSION \"\"\n" * 200, **kw) as rec:
        pid = rec._proc.pid  # noqa: SLF001 - the bench reads the child's CPU from /proc
        time.sleep(1.0)  # start-up (imports, header) is not the steady cost
        t0 = time.monotonic_ns()
        cpu0 = wall0 = None
        for k in range(n):
            if k == warm:
                cpu0, wall0, loop_ns = cpu_s(pid), time.monotonic(), 0
            a = time.thread_time_ns()
            for direction, frame in frames[k]:
                rec.log_frame(direction, frame)
            rec.log_state(states[k])
            loop_ns += time.thread_time_ns() - a
            left = t0 + (k + 1) * period_ns - time.monotonic_ns()
            if left > 0:
                time.sleep(left / 1e9)
        cpu1, wall1 = cpu_s(pid), time.monotonic()
        dropped = sum(rec.stats().dropped.values())
    measured = n - warm
    size = path.stat().st_size
    log = read_log(path)
    return {"recorder_cpu_us_per_cycle": (cpu1 - cpu0) * 1e6 / measured,
            "loop_cpu_us_per_cycle": loop_ns / 1e3 / measured,
            "mcap_bytes_per_cycle": size / n, "dropped": dropped,
            "states_read": len(log.states), "wall_s": wall1 - wall0}


def in_process(args: argparse.Namespace) -> dict[str, float]:
    """The recorder process's decode + write path alone, in this process: CPU µs per cycle."""
    import io

    from spray_hil.runtime import record_wire as wire
    from spray_hil.runtime.recorder_proc import McapRecordWriter

    rng = random.Random(0)
    period_ns = int(1e9 / args.rate)
    n = int(args.seconds * args.rate)
    stream = bytearray()
    for k in range(n):
        for direction, frame in cycle_frames(k, k * period_ns):
            stream += wire.pack_frame(time.time_ns(), direction, frame, frame.timestamp_ns)
        stream += wire.pack_state(time.time_ns(), realistic_state(rng, k, period_ns))
    settings = {"config_text": "{}", "dbc_text": None, "chunk_size": (args.chunk_kib or 128) * 1024,
                "flush_interval_s": 0.25, "stats_interval_s": 1.0, "pose_every": 10,
                "compression": args.compression or "zstd", "time_mode": "realtime", "start_unix_ns": 0}
    results = []
    for _ in range(args.repeat):
        out = io.BytesIO()
        writer = McapRecordWriter(out, settings)
        writer.begin()
        profile = None
        if args.profile:
            import cProfile
            profile = cProfile.Profile(time.process_time)
            profile.enable()
        t0 = time.process_time()
        writer.records(stream)
        writer.end()
        results.append((time.process_time() - t0) * 1e6 / n)
        if profile is not None:
            import pstats
            profile.disable()
            pstats.Stats(profile, stream=sys.stderr).sort_stats("tottime").print_stats(25)
    return {"decode_write_cpu_us_per_cycle": statistics.median(results),
            "mcap_bytes_per_cycle": len(out.getvalue()) / n}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"))
    ap.add_argument("--chunk-kib", type=int)
    ap.add_argument("--in-process", action="store_true",
                    help="time the recorder's decode + write path alone (no pipe, no process)")
    ap.add_argument("--profile", action="store_true", help="with --in-process: cProfile to stderr")
    args = ap.parse_args()
    if args.in_process:
        json.dump({k: round(v, 2) for k, v in in_process(args).items()}, sys.stdout)
        print()
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        runs = [one_run(args, Path(tmp), i) for i in range(args.repeat)]
    out = {k: round(statistics.median(r[k] for r in runs), 2) for k in runs[0]}
    out["runs"] = [{k: round(v, 1) for k, v in r.items()} for r in runs]
    out.update(rate_hz=args.rate, seconds=args.seconds,
               compression=args.compression or "default", chunk_kib=args.chunk_kib or "default")
    json.dump(out, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
