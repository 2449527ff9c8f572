"""``spray-hil bench sim|hil|telemetry``: benchmarks. They measure and report; nothing here asserts time."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from spray_hil.runtime.sim_cli import positive_float



BENCH_HIL = {
    # the benchmark measures the loop: it must not end at the first stall the way the robot's safety
    # limits (25 ms stall, 10 missed feedbacks, 50 ms watchdog) end a run; overruns are counted instead
    "drive_logic": {"watchdog_timeout_ns": 1_000_000_000},
    "loop": {"max_stall_s": 1.0, "max_missed_feedback": 1000},
}


def _bench_config(config: str | None) -> str:
    import tempfile

    import yaml

    from spray_hil.config import resolve_config
    from spray_hil.resources import builtin_config

    resolve_config(config)  # an empty or invalid file is refused as itself, not after the merge below
    if config and Path(config).exists():
        text, name = Path(config).read_text(), Path(config).name
    else:
        text, name = builtin_config(config or "asr").read_text(), f"{config or 'asr'}.yaml"
    data = yaml.safe_load(text) or {}
    hil = data.setdefault("hil", {})
    for section, values in BENCH_HIL.items():
        hil.setdefault(section, {}).update(values)
    out = Path(tempfile.mkdtemp(prefix="spray-hil-bench-")) / name
    out.write_text(yaml.safe_dump(data))
    return str(out)


def bench_hil(config: str | None, rates: list[float], duration_s: float, as_json: bool) -> int:
    """Hub, virtual drives (real time) and the controller as three processes, per control rate."""
    config = _bench_config(config)
    from spray_hil.runtime.hil_cli import _last_json, _Proc
    from spray_hil.virtual_bus.hub import parse_ready_line

    rows: list[dict[str, Any]] = []
    console = Console(stderr=True)
    for rate in rates:
        hub = _Proc([sys.executable, "-m", "spray_hil.virtual_bus.hub", "--port", "0", "--stats-json"], "socketcand-hub ready")
        parsed = parse_ready_line(hub.ready_line)
        assert parsed is not None
        bus = ["--interface", "socketcand", "--host", "127.0.0.1", "--port", str(parsed[1]), "--channel", "can0", "--time-mode", "realtime"]
        common = ["--config", config] if config else []
        drives = None
        try:
            drives = _Proc([sys.executable, "-m", "spray_hil.cli", "drive-sim", "--json", "--rate", str(rate), *common, *bus], "drive-sim ready")
            if not as_json:
                console.print(f"bench hil: {rate:g} Hz for {duration_s:g} s …")
            run = subprocess.run(
                [sys.executable, "-m", "spray_hil.cli", "run", "--json", "--no-log", "--no-telemetry", "--rate", str(rate),
                 "--duration", str(duration_s), *common, *bus],
                capture_output=True, text=True, timeout=duration_s * 10 + 60,
            )
        finally:
            if drives is not None:
                drives.stop()
            hub_out = hub.stop()[0]
        summary = _last_json(run.stdout)
        stats = _last_json(hub_out)
        ch = (stats.get("channels") or {}).get("can0", {})
        timing = summary.get("timing", {})
        rows.append({
            "rate_hz": rate, "duration_s": duration_s, "fault": summary.get("fault", "no summary"),
            "achieved_rate_hz": timing.get("achieved_rate_hz"), "overruns": timing.get("overruns"),
            "missed_feedback": timing.get("missed_feedback"), "jitter_us": timing.get("jitter_us"),
            "latency_us": timing.get("latency_us"), "compute_us": timing.get("compute_us"),
            "cpu_us_per_cycle": timing.get("cpu_us_per_cycle"), "bus_load": ch.get("bus_load"),
            "bus_bitrate_bps": stats.get("bitrate_bps"), "frames_routed": ch.get("frames_routed"),
        })
    if as_json:
        print(json.dumps(rows))
        return 0
    table = Table(title="HIL loop through the socketcand hub, real time (one run each, shared machine)")
    for col in ("rate [Hz]", "achieved [Hz]", "overruns", "missed fb", "jitter p50/p99/max [µs]", "cmd→fb p50/p99 [µs]", "CPU/cycle [µs]", "bus load @1 Mbit/s"):
        table.add_column(col, justify="right")
    for r in rows:
        j, lat = r["jitter_us"] or {}, r["latency_us"] or {}
        table.add_row(
            f"{r['rate_hz']:g}", f"{r['achieved_rate_hz'] or float('nan'):.1f}", str(r["overruns"]), str(r["missed_feedback"]),
            f"{j.get('p50', float('nan')):.0f} / {j.get('p99', float('nan')):.0f} / {j.get('max', float('nan')):.0f}",
            f"{lat.get('p50', float('nan')):.0f} / {lat.get('p99', float('nan')):.0f}",
            f"{r['cpu_us_per_cycle'] or float('nan'):.0f}", f"{100 * (r['bus_load'] or 0):.1f} %",
        )
    Console().print(table)
    for r in rows:
        if r["fault"]:
            Console().print(f"{r['rate_hz']:g} Hz: stopped: {r['fault']}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "sim":
        from spray_hil.config import resolve_config
        from spray_hil.runtime.bench_sim import bench_sim

        return bench_sim(resolve_config(args.config), args.json)
    if args.what == "hil":
        return bench_hil(args.config, args.rate or [500.0, 1000.0], args.duration or 60.0, args.json)
    return subprocess.call([sys.executable, "-m", "spray_hil.runtime.bench_telemetry", *(["--json"] if args.json else [])])


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmarks: simulator speed, HIL loop timing, telemetry/logging cost")
    p.add_argument("what", choices=("sim", "hil", "telemetry"))
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--rate", type=positive_float, action="append", metavar="HZ", help="hil: control rate(s) (default 500 and 1000)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="hil: seconds per rate (default 60)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
