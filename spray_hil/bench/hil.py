"""``spray-hil bench hil``: the real-time HIL loop beside the machine's floor, measured in one run.

For each rate: first the floor (:mod:`spray_hil.bench.floor`, a bare loop that only sleeps to
the same deadlines under the same ``hil.realtime`` settings), then the rig — hub, virtual drives
(real time) and the controller; by default (``--layout attached``) the drives run on the hub's
own bus in one process (``drive-sim --host-bus``: its CPU is reported as ``drives``, ``hub`` is
null), with ``--layout separate`` as three processes; with the shipped safety limits (``--relaxed``:
the rig's relaxed ones, :data:`spray_hil.runtime.rig.RELAXED_HIL`), telemetry and the flight
recorder on, exactly as ``spray-hil run`` runs on the robot. ``--flood``: another client floods a
high id at full speed through the hub meanwhile (:mod:`spray_hil.bench.flood`; with
``--emulate-bitrate`` it keeps the emulated wire full).

CPU per cycle is read from the OS for each process (``utime + stime`` of ``/proc/PID/stat``,
the controller's children — the recorder — apart) over the steady part of the run, not from
inside: it is the figure that transfers to another machine. ``--json`` prints one object per
rate (a list when several rates are given).
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from spray_hil.bench.flood import Flooder
from spray_hil.bench.procfs import cpu_s, descendants, machine_percent, machine_ticks
from spray_hil.config import resolve_config
from spray_hil.errors import SprayHilError
from spray_hil.runtime import rig

@dataclass
class CpuSampler:
    """Samples the CPU time of named processes (and of the controller's children) every ``every_s``."""

    pids: dict[str, int]
    every_s: float = 0.2
    samples: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _children: dict[int, float] = field(default_factory=dict)
    #: (monotonic time, the machine's (steal, total) ticks) beside each sample
    machine: list[tuple[float, tuple[int, int]]] = field(default_factory=list)

    def _sample(self) -> None:
        now = time.monotonic()
        cpu: dict[str, float] = {}
        for name, pid in self.pids.items():
            value = cpu_s(pid)
            if value is not None:
                cpu[name] = value
        for kid in descendants(self.pids["controller"]):
            value = cpu_s(kid)
            if value is not None:
                self._children[kid] = value  # a child that exits keeps its last reading
        cpu["controller_children"] = sum(self._children.values())
        self.samples.append((now, cpu))
        ticks = machine_ticks()
        if ticks is not None:
            self.machine.append((now, ticks))

    def start(self) -> CpuSampler:
        def run() -> None:
            while not self._stop.wait(self.every_s):
                self._sample()

        self._sample()
        threading.Thread(target=run, name="cpu-sampler", daemon=True).start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def per_cycle_us(self, start_s: float, end_s: float, rate_hz: float) -> dict[str, float | None]:
        """CPU per control period of each process between two monotonic times (nearest samples)."""
        window = [(t, c) for t, c in self.samples if start_s <= t <= end_s]
        out: dict[str, float | None] = {}
        if len(window) < 2:
            return {name: None for name in (*self.pids, "controller_children")}
        (t0, c0), (t1, c1) = window[0], window[-1]
        periods = (t1 - t0) * rate_hz
        for name in (*self.pids, "controller_children"):
            if name in c0 and name in c1 and periods > 0:
                out[name] = (c1[name] - c0[name]) / periods * 1e6
            else:
                out[name] = None
        return out

    def machine_percent(self, start_s: float, end_s: float) -> dict[str, float | None]:
        """The share of the machine's CPU time the hypervisor stole between two monotonic times."""
        window = [ticks for t, ticks in self.machine if start_s <= t <= end_s]
        return machine_percent(window[0], window[-1]) if window else machine_percent(None, None)


def _floor(config: str, rate: float, duration_s: float) -> dict[str, Any]:
    argv = [sys.executable, "-m", "spray_hil.bench.floor", "--rate", str(rate), "--duration", str(duration_s),
            "--config", config]
    with rig.Child(argv, name="floor") as child:
        done = child.wait(duration_s * 5 + 60)
    result = rig.last_json(done.stdout)
    if not result:
        raise SprayHilError(f"bench hil: the floor loop printed nothing: {done.stderr.strip()[-400:]}")
    return result


def bench_once(config: str, rate: float, duration_s: float, *, emulate_bitrate: bool = False,
               faults: str | None = None, out_dir: Path | None = None, attached: bool = True,
               flood: bool = False) -> dict[str, Any]:
    """Floor, then the rig at ``rate`` for ``duration_s``: one result object (see the module doc).

    ``flood``: another client floods :data:`~spray_hil.bench.flood.FLOOD_ID` at full speed through
    the hub from a second before the controller starts to its end (its frames, and why it ended
    if early, under ``"flood"``).
    """
    cfg = resolve_config(config)
    floor = _floor(config, rate, min(duration_s, 20.0))
    out = out_dir or Path(tempfile.mkdtemp(prefix="spray-hil-bench-"))
    log = out / f"bench-{rate:g}hz.mcap"
    fault_args = ["--faults", faults] if faults else []
    hub_args = [*rig.hub_realtime_args(cfg, "realtime"), *fault_args, *(["--emulate-bitrate"] if emulate_bitrate else [])]
    common = ["--config", config, "--rate", str(rate)]
    with (rig.hub_and_drives("realtime", [*common, *fault_args], hub_args, attached=attached) as (hub, drives, port),
          Flooder(port) if flood else contextlib.nullcontext() as flooder):
        if flooder is not None:
            time.sleep(1.0)  # the flood is on, and the wire full, before the loop starts
        telemetry_port = rig.free_port()
        with rig.start_controller(port, "realtime", "--duration", str(duration_s), "--log", str(log),
                                  "--telemetry-port", str(telemetry_port), *common) as ctrl:
            pids = {"controller": ctrl.pid, "drives": drives.pid, **({} if attached else {"hub": hub.pid})}
            sampler = CpuSampler(pids).start()
            started = time.monotonic()
            try:
                run = ctrl.wait(duration_s * 10 + 60)
            except SprayHilError:
                run = ctrl.stop()
            ended = time.monotonic()
            sampler.stop()
    summary = rig.last_json(run.stdout)
    if not summary:
        raise SprayHilError(f"bench hil: the controller printed no summary (exit {run.returncode}): "
                            f"{run.stderr.strip()[-600:]}")
    stats, drive_summary = rig.bus_summary(hub, drives, attached)
    ch = (stats.get("channels") or {}).get("can0", {})
    timing = summary.get("timing", {})
    # the steady part: after start-up (imports, Zenoh, the first SYNC) and before the summary
    warm = min(3.0, duration_s / 4)
    loop_end = min(ended, started + warm + duration_s) - 0.5
    cpu = sampler.per_cycle_us(started + warm, loop_end, rate)
    # attached: the hub and the drives are one process, reported as "drives" ("hub" is then null)
    cpu_out = {"controller": cpu.get("controller"), "drives": cpu.get("drives"), "hub": cpu.get("hub"),
               "recorder": cpu.get("controller_children")}
    parts = [cpu_out["controller"], cpu_out["drives"], cpu_out["hub"] if not attached else 0.0]
    cpu_out["total"] = None if any(v is None for v in parts) else sum(v for v in parts if v is not None)
    return {
        "rate_hz": rate, "duration_s": duration_s, "cycles": timing.get("cycles"),
        "achieved_rate_hz": timing.get("achieved_rate_hz"), "overruns": timing.get("overruns"),
        "missed_feedback": timing.get("missed_feedback"), "safety_stop": summary.get("fault") or None,
        # the SYNCs a drive held its last command at, and the cycles whose SYNC left ≥ half a period
        # late (sent late, sampled then: the observer takes their time; the floor's late_half_periods)
        "stale_commands": timing.get("stale_commands"),
        "late_samples": timing.get("late_samples"),
        # cycles run as one compiled call (drivers/cycle_lane.py); the rest ran in Python
        "compiled_cycles": timing.get("compiled_cycles"),
        "jitter_us": timing.get("jitter_us"), "latency_us": timing.get("latency_us"),
        "compute_us": timing.get("compute_us"), "cpu_us_per_cycle": cpu_out,
        "floor": {"lateness_us": floor["lateness_us"], "late_periods": floor["late_periods"],
                  "late_half_periods": floor["late_half_periods"],
                  "cycles": floor["cycles"], "cpu_us_per_cycle": floor["cpu_us_per_cycle"],
                  "round_trip_us": floor.get("round_trip_us"), "round_trip_tcp_us": floor.get("round_trip_tcp_us"),
                  "machine": floor.get("machine")},
        "realtime": {"controller": summary.get("realtime"), "floor": floor.get("realtime")},
        "bus_load": ch.get("bus_load"), "bus_bitrate_bps": stats.get("bitrate_bps"),
        "frames_routed": ch.get("frames_routed"), "emulate_bitrate": emulate_bitrate, "faults": faults,
        "interface": cfg.hil.transport.interface, "layout": "attached" if attached else "separate",
        "telemetry": {k: (summary.get("telemetry") or {}).get(k) for k in ("offered", "published", "dropped")},
        "recorder_failed": summary.get("recorder_failed"), "log": str(log),
        "flood": flooder.summary() if flooder is not None else None,
        # the virtual drives' physics: SYNCs taken, plant periods computed, SYNCs handled half a
        # period or more after they were on the bus, free-run periods undone for a SYNC learnt late;
        # the latest SYNC's lateness and what the drives' process did meanwhile (virtual_bus/stall_watch.py)
        "drives": {k: drive_summary.get(k) for k in _DRIVE_KEYS},
        "machine": sampler.machine_percent(started + warm, loop_end),
    }


_DRIVE_KEYS = ("syncs", "physics_steps", "late_syncs", "free_run_undone", "stall")


def bench_hil(config: str | None, rates: list[float], duration_s: float, as_json: bool, *,
              relaxed: bool = False, emulate_bitrate: bool = False, faults: str | None = None,
              layout: str | None = None, flood: bool = False) -> int:
    """Run the benchmark at each of ``rates``; a table, or JSON (one object, or a list for several rates)."""
    source = rig.config_with_hil(config, rig.RELAXED_HIL if relaxed else {})
    cfg = resolve_config(str(source))
    layout = layout or rig.default_layout(cfg)
    rig.check_layout(cfg, layout)
    rows: list[dict[str, Any]] = []
    console = Console(stderr=True)
    for rate in rates:
        if not as_json:
            console.print(f"bench hil: floor, then the rig at {rate:g} Hz for {duration_s:g} s …")
        rows.append(bench_once(str(source), rate, duration_s, emulate_bitrate=emulate_bitrate, faults=faults,
                               attached=layout == "attached", flood=flood))
    if as_json:
        print(json.dumps(rows[0] if len(rows) == 1 else rows))
        return 0
    _table(rows, relaxed)
    return 0


def _f(value: Any, fmt: str = ".0f") -> str:
    return "—" if value is None else format(value, fmt)


def _table(rows: list[dict[str, Any]], relaxed: bool) -> None:
    limits = "relaxed limits" if relaxed else "shipped limits"
    table = Table(title=f"HIL loop, real time, telemetry + recording on, {limits} (one run each, shared machine)")
    for col in ("rate [Hz]", "achieved [Hz]", "overruns", "missed fb", "jitter p50/p99/max [µs]",
                "SYNC→fb p50/p99 [µs]", "CPU/cycle ctl/drv/hub/rec [µs]", "floor late p50/p99 [µs]",
                "floor late ≥1 / ≥½ period", "bus load"):
        table.add_column(col, justify="right")
    for r in rows:
        j, lat, c = r["jitter_us"] or {}, r["latency_us"] or {}, r["cpu_us_per_cycle"]
        fl = r["floor"]["lateness_us"]
        table.add_row(
            f"{r['rate_hz']:g}", _f(r["achieved_rate_hz"], ".1f"), str(r["overruns"]), str(r["missed_feedback"]),
            f"{_f(j.get('p50'))} / {_f(j.get('p99'))} / {_f(j.get('max'))}",
            f"{_f(lat.get('p50'))} / {_f(lat.get('p99'))}",
            f"{_f(c['controller'])} / {_f(c['drives'])} / {_f(c['hub'])} / {_f(c['recorder'])}",
            f"{_f(fl['p50'])} / {_f(fl['p99'])}",
            f"{r['floor']['late_periods']} / {r['floor']['late_half_periods']} in {r['floor']['cycles']}",
            f"{100 * (r['bus_load'] or 0):.1f} %",
        )
    Console().print(table)
    for r in rows:
        steal = (r.get("machine") or {}).get("steal_percent")
        if steal is not None:
            Console().print(f"{r['rate_hz']:g} Hz: meanwhile the hypervisor stole {steal:.1f} % of the machine's CPU time")
        if r["flood"] is not None:
            fl = r["flood"]
            Console().print(f"{r['rate_hz']:g} Hz: beside a client flooding {fl['id']}: {fl['frames_sent']} frames "
                            f"written{'' if fl['ended_by'] is None else ', ended early: ' + fl['ended_by']}")
        if r["safety_stop"]:
            Console().print(f"{r['rate_hz']:g} Hz: safety stop: {r['safety_stop']}")
