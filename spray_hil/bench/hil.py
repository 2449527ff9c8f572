"""``spray-hil bench hil``: hub, virtual drives (real time) and the controller as three processes, per rate.

The benchmark measures the loop: it must not end at the first stall the way the robot's safety
limits end a run, so it runs on the rig's relaxed limits (:data:`spray_hil.runtime.rig.RELAXED_HIL`)
and overruns are counted instead.
"""

from __future__ import annotations

import json
from typing import Any

from rich.console import Console
from rich.table import Table

from spray_hil.errors import SprayHilError
from spray_hil.runtime import rig


def _bench_once(config: str, rate: float, duration_s: float) -> dict[str, Any]:
    common = ["--config", config, "--rate", str(rate)]
    with rig.hub_and_drives("realtime", common) as (hub, _drives, port):
        with rig.start_controller(port, "realtime", "--no-log", "--no-telemetry", "--duration", str(duration_s),
                                  *common) as ctrl:
            try:
                run = ctrl.wait(duration_s * 10 + 60)
            except SprayHilError:
                run = ctrl.stop()
    summary = rig.last_json(run.stdout)
    stats = hub.last_json()
    ch = (stats.get("channels") or {}).get("can0", {})
    timing = summary.get("timing", {})
    return {
        "rate_hz": rate, "duration_s": duration_s, "fault": summary.get("fault", "no summary"),
        "achieved_rate_hz": timing.get("achieved_rate_hz"), "overruns": timing.get("overruns"),
        "missed_feedback": timing.get("missed_feedback"), "jitter_us": timing.get("jitter_us"),
        "latency_us": timing.get("latency_us"), "compute_us": timing.get("compute_us"),
        "cpu_us_per_cycle": timing.get("cpu_us_per_cycle"), "bus_load": ch.get("bus_load"),
        "bus_bitrate_bps": stats.get("bitrate_bps"), "frames_routed": ch.get("frames_routed"),
    }


def bench_hil(config: str | None, rates: list[float], duration_s: float, as_json: bool) -> int:
    """Run the benchmark at each of ``rates`` and print a table (or one JSON list with ``as_json``)."""
    relaxed = str(rig.config_with_hil(config, rig.RELAXED_HIL))
    rows: list[dict[str, Any]] = []
    console = Console(stderr=True)
    for rate in rates:
        if not as_json:
            console.print(f"bench hil: {rate:g} Hz for {duration_s:g} s …")
        rows.append(_bench_once(relaxed, rate, duration_s))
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
