"""How far off the line a real-time HIL run ends, beside the offline simulator: a measurement.

The run of ``tests/runtime/test_hil.py::test_realtime_hil_tracks_the_line`` (the ``straight``
scenario, 1 m off the line at the start, 500 Hz, the real-time tests' relaxed limits), repeated:
a hub, ``drive-sim --time-mode realtime`` and ``spray-hil run --time-mode realtime`` in their own
processes. Prints, per run, the final position error as the controller's odometry sees it, the
overruns and missed feedbacks, and the drives' ``late_syncs`` (SYNCs they handled half a period
or more after their time on the bus) and ``free_run_undone``; then the offline simulator's final
error for the same duration. Not part of ``make test``; docs/performance.md has the figures.

    python tools/realtime_track.py [--runs 3] [--duration 5] [--log-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from spray_hil.config import load_config_file
from spray_hil.runtime.rig import RELAXED_HIL, config_with_hil, last_json, start_controller, start_drives, start_hub
from spray_hil.simulator import simulate


def one_run(cfg_path: Path, duration_s: float, log: Path | None) -> dict[str, object]:
    hub, port = start_hub()
    try:
        drives = start_drives(port, "realtime", config=cfg_path)
        try:
            logging = ("--log", str(log)) if log is not None else ("--no-log",)
            run = start_controller(port, "realtime", "--duration", str(duration_s), "--no-telemetry", *logging,
                                   config=cfg_path).wait(120 + 2 * duration_s)
        finally:
            _, drive_out, _ = drives.stop()
    finally:
        hub.kill()
    summary, drive_summary = last_json(run.stdout), last_json(drive_out)
    timing = summary.get("timing", {})
    return {
        "exit": run.returncode, "fault": summary.get("fault") or None,
        "final_position_error_m": summary.get("final_position_error_m"),
        "overruns": timing.get("overruns"), "missed_feedback": timing.get("missed_feedback"),
        "late_samples": timing.get("late_samples"),
        "late_syncs": drive_summary.get("late_syncs"), "free_run_undone": drive_summary.get("free_run_undone"),
        "log": None if log is None else str(log),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="runs (default 3)")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per run (default 5, as the test)")
    ap.add_argument("--log-dir", type=Path, help="record each run's MCAP log here")
    args = ap.parse_args(argv)
    if not 1 <= args.runs <= 1000 or not 0.5 <= args.duration <= 600:
        print("realtime_track: error: --runs must be 1..1000 and --duration 0.5..600 s", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="realtime-track-"))
    cfg_path = config_with_hil("asr", RELAXED_HIL, tmp)
    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
    for i in range(args.runs):
        log = None if args.log_dir is None else args.log_dir / f"run{i + 1}.mcap"
        print(json.dumps({"run": i + 1, **one_run(cfg_path, args.duration, log)}), flush=True)
    offline = simulate(load_config_file(cfg_path), "straight", args.duration).metrics["final_position_error_m"]
    print(json.dumps({"offline_final_position_error_m": offline}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
