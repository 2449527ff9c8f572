"""``spray-hil run`` and ``demo``: the controller's side of the HIL in the CLI.

The drive side, ``drive-sim``, is :mod:`spray_hil.cli.drive_sim`; the bus and real-time
options both take are in :mod:`spray_hil.cli.hil_common`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from spray_hil.cli.common import (
    CONTROLLERS,
    DEMO_DURATION_S,
    PORT,
    RUN_DURATION_S,
    SCENARIOS,
    SEED,
    TIME_MODES,
    bounded_help,
    command_unit,
    metrics_table,
)
from spray_hil.cli.hil_common import add_bus_args, apply_hil_realtime, transport_overrides, with_rate
from spray_hil.config import Config, resolve_config
from spray_hil.errors import DriveFaultError, SprayHilError
from spray_hil.hil_config import HilConfig
from spray_hil.sinks import SinkFanout

DEMO_DEFAULT_S = 12.0
FOXGLOVE_DEFAULT_PORT = 8765  # spray_hil.runtime.foxglove.DEFAULT_PORT, without importing the SDK


# ------------------------------------------------------------------- run


def _open_drives(cfg: Config, hil: HilConfig, recorder: Any) -> Any:
    """The configured drive pair, its frames tapped into ``recorder`` (a FlightRecorder, or None)."""
    from spray_hil.drivers.can_drive import CanDrivePair
    from spray_hil.drivers.registry import get_driver_class

    cls = get_driver_class(hil.loop.driver)
    on_frame = None if recorder is None else recorder.log_frame
    if hil.loop.driver == "cia402":  # its bring-up needs the motor, the drive and hil.cia402
        return cls.open(transport=hil.transport, protocol=hil.protocol, config=cfg.model_copy(update={"hil": hil}),
                        on_frame=on_frame)
    # a cycle's frames in one call where the bus has the raw path (CanDrivePair's on_frames)
    batched = {} if recorder is None or not issubclass(cls, CanDrivePair) else {"on_frames": recorder.log_raw_frames}
    # the driver's own silence bound follows the drives' configured heartbeat (1.5 periods)
    return cls.open(transport=hil.transport, protocol=hil.protocol, on_frame=on_frame,
                    heartbeat_period_ns=hil.drive_logic.heartbeat_period_ns, **batched)


def _run_once(cfg: Config, hil: HilConfig, scenario: str, duration: float | None, telemetry: Any, recorder: Any,
              summary: dict[str, Any]) -> Any:
    """One unsupervised ControlLoop; fills ``summary``, returns the trace (None after a fault)."""
    from spray_hil.runtime.loop import ControlLoop

    trace = None
    with _open_drives(cfg, hil, recorder) as drives:
        loop = ControlLoop(cfg, hil, scenario, drives, duration_s=duration, telemetry=telemetry, recorder=recorder)  # type: ignore[arg-type]
        try:
            result = loop.run()
            summary.update(result.metrics)
            summary["timing"] = result.timing
            summary["stopped_by"] = result.stopped_by_signal
            summary["fault"] = ""
            trace = result.trace
        except DriveFaultError as exc:
            summary["fault"] = str(exc)
            summary["fault_detail"] = loop.fault_detail
            if loop.last_result is not None:  # the cycles before the stop
                summary.update(loop.last_result.metrics)
                summary["timing"] = loop.last_result.timing
        summary["drive_health"] = _health_json(drives.health())
    return trace


def run_hil(cfg: Config, hil: HilConfig, scenario: str, duration: float | None, log_path: Path | None, out_dir: Path | None,
            supervise: bool = False, foxglove: Any = None) -> dict[str, Any]:
    """One controller run against the configured drives; returns the JSON summary.

    ``supervise``: outlive safety stops and lost links (:mod:`spray_hil.runtime.supervisor`).
    ``foxglove``: a :class:`~spray_hil.runtime.foxglove.FoxgloveSettings` to serve the live
    view (:mod:`spray_hil.runtime.foxglove`), or None.
    """
    from spray_hil.drivers.transport import quiet_socketcand_logger  # python-can: not at import time

    quiet_socketcand_logger()
    recorder = telemetry = watch = fox = None
    summary: dict[str, Any] = {"scenario": scenario, "controller": cfg.controller.kind}
    # one start for the flight record and the live Foxglove view: a lockstep run's two clocks agree
    start_unix_ns = time.time_ns()
    try:
        if log_path is not None and hil.recorder.enabled:
            from spray_hil.runtime.recorder import FlightRecorder

            log_path.parent.mkdir(parents=True, exist_ok=True)
            from spray_hil.resources import dbc_text

            dbc = dbc_text()
            recorder = FlightRecorder(log_path, config_json=_config_json(cfg, hil, scenario), dbc_text=dbc,
                                      queue_size=hil.recorder.queue_size, time_mode=hil.loop.time_mode,
                                      start_unix_ns=start_unix_ns)
        if hil.telemetry.enabled:
            from spray_hil.runtime.telemetry import TelemetryPublisher

            telemetry = TelemetryPublisher(hil.telemetry, cfg.robot.name, cfg.controller.rate_hz)
            telemetry.set_config(_config_json(cfg, hil, scenario))
        if foxglove is not None:
            from spray_hil.runtime.foxglove import FoxgloveSink

            fox = FoxgloveSink(foxglove, cfg.robot.name, cfg.controller.rate_hz, time_mode=hil.loop.time_mode,
                               start_unix_ns=start_unix_ns)
            summary["foxglove_url"] = fox.url
            # the rig and the demo wait for this line (stdout is the JSON summary's at the end)
            print(f"spray-hil run: Foxglove live view on {fox.url}", file=sys.stderr, flush=True)
        # the loop takes one live sink: Zenoh and Foxglove side by side (spray_hil/sinks.py)
        live = SinkFanout(telemetry, fox) if fox is not None else telemetry
        watch = _watch_recorder(recorder, SinkFanout(telemetry, fox))
        # last, so that only this (the loop's) thread runs SCHED_FIFO: the recorder's and
        # telemetry's threads, started above, keep the normal scheduler (the policy is per thread)
        summary["realtime"] = apply_hil_realtime(hil, "run")
        trace = None
        if supervise:
            from spray_hil.runtime.supervisor import Supervisor

            # reconnect attempts must be short: the supervisor backs off between them
            fast = hil.model_copy(update={"transport": hil.transport.model_copy(update={"connect_timeout_ns": 250_000_000})})
            sup = Supervisor(cfg, hil, scenario, lambda: _open_drives(cfg, fast, recorder), duration_s=duration,  # type: ignore[arg-type]
                             telemetry=live, recorder=recorder)
            summary.update(sup.run())
        else:
            trace = _run_once(cfg, hil, scenario, duration, live, recorder, summary)
        if out_dir is not None and trace is not None and trace.t_s.size > 1:
            from spray_hil.cli.figures import plot_run

            summary["figures"] = [str(f) for f in plot_run(trace, f"HIL {scenario} / {cfg.controller.kind}", out_dir, command_unit(cfg))]
    finally:
        if watch is not None:
            watch.set()
        if telemetry is not None:
            stats = telemetry.stats()
            summary["telemetry"] = dataclasses.asdict(stats) if dataclasses.is_dataclass(stats) else dict(stats)
            telemetry.close()
        if fox is not None:
            fox.close()
            summary["foxglove"] = dataclasses.asdict(fox.stats())
        if recorder is not None:
            recorder.close()
            summary["log"] = str(log_path)
            summary["recorder_failed"] = recorder.failed_reason
    return summary


def _watch_recorder(recorder: Any, live: SinkFanout) -> threading.Event | None:
    """Publish a recorder failure (disk full, I/O error) live as a fault; control goes on."""
    if recorder is None or live.empty:
        return None
    done = threading.Event()

    def watch() -> None:
        while not done.wait(0.05):
            if recorder.failed:
                live.log_fault(time.monotonic_ns(), "recorder", "recorder_failed",
                               f"flight log stopped, control continues: {recorder.failed_reason}")
                return

    threading.Thread(target=watch, name="recorder-watch", daemon=True).start()
    return done


def _config_json(cfg: Config, hil: HilConfig, scenario: str) -> dict[str, Any]:
    return {"scenario": scenario, "config": cfg.model_dump(mode="json"), "hil": hil.model_dump(mode="json")}


def _health_json(health: Any) -> dict[str, Any]:
    return {
        "link_up": health.link_up,
        "timeouts": health.timeouts,
        "cycles": health.cycles,
        "link_error": health.link_error,
        "rejected": dict(health.rejected),
        "nodes": [{"node": n.node_id, "state": None if n.state is None else n.state.name, "faults": int(n.faults)} for n in health.nodes],
    }


def _stamp() -> str:
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def cmd_run(args: argparse.Namespace) -> int:
    cfg = with_rate(resolve_config(args.config).with_controller(args.controller), args)
    if args.seed is not None:
        cfg = cfg.model_copy(update={"seed": args.seed})
    cfg = transport_overrides(cfg, args)
    hil = cfg.hil
    log = Path(args.log) if args.log else (None if args.no_log else Path("out/run") / f"{cfg.robot.name}-{_stamp()}.mcap")
    # omitted or 0: until SIGINT/SIGTERM or the end of the trajectory (only rows ends)
    duration = math.inf if not args.duration else args.duration
    summary = run_hil(cfg, hil, args.scenario, duration, log, Path(args.out) if args.out else None,
                      args.supervise, _foxglove_settings(args))
    if args.json:
        print(json.dumps(summary, default=str), flush=True)
    else:
        _print_summary(summary, cfg)
    if summary["fault"]:
        print(f"spray-hil run: safety stop: {summary['fault']}", file=sys.stderr)
        return 3
    return 0


def _foxglove_settings(args: argparse.Namespace) -> Any:
    """``--foxglove [PORT]`` / ``--foxglove-host`` as FoxgloveSettings, or None when not asked for."""
    if getattr(args, "foxglove", None) is None:
        return None
    from spray_hil.runtime.foxglove import FoxgloveSettings

    return FoxgloveSettings(host=args.foxglove_host, port=args.foxglove)


_LOOPBACK_TCP_PREFIX = "tcp/127.0.0.1:"


def _viewer_hint(cfg: Config, args: argparse.Namespace) -> str:
    """The exact commands to watch the demo live: its Zenoh endpoint, and Foxglove if served."""
    tel = cfg.hil.telemetry
    if args.telemetry_port is not None:
        endpoint: str | None = f"{_LOOPBACK_TCP_PREFIX}{args.telemetry_port}"
    else:
        endpoint = tel.listen[0] if tel.enabled and tel.listen else None
    if endpoint is not None:
        hint = f"watch live with: spray-hil telemetry --robot {cfg.robot.name} --connect {endpoint}"
    else:
        hint = "telemetry is off in this config (hil.telemetry)"
    if args.foxglove is not None:
        hint += (f"; in Foxglove open ws://{args.foxglove_host}:{args.foxglove} with the layout "
                 "configs/foxglove/spray-hil.json")
    return hint


def _demo_telemetry_port(cfg: Config, args: argparse.Namespace) -> int | None:
    """A free port for the demo's telemetry when its config's loopback port is taken (another demo
    running), else None: the config's own. A port given with ``--telemetry-port`` is kept as it is
    (taken, it fails with Zenoh's message), as is any endpoint other than one ``tcp/127.0.0.1:PORT``."""
    from spray_hil.runtime import rig

    tel = cfg.hil.telemetry
    if args.telemetry_port is not None or not tel.enabled or len(tel.listen) != 1:
        return None
    port = tel.listen[0].removeprefix(_LOOPBACK_TCP_PREFIX)
    if port == tel.listen[0] or not port.isdigit():
        return None
    return rig.free_port() if rig.port_in_use(int(port)) else None


def _print_summary(summary: dict[str, Any], cfg: Config, title: str = "HIL run") -> None:
    console = Console()
    if "rms_position_error_m" in summary:
        console.print(metrics_table([summary], f"{title}: {summary['scenario']} — {cfg.robot.name} (pose from odometry)", command_unit(cfg)))
    t = summary.get("timing")
    if t:
        table = Table(title="loop timing")
        for col in ("mode", "rate [Hz]", "achieved [Hz]", "overruns", "jitter p50/p99/max [µs]", "cmd→feedback p50/p99 [µs]", "CPU/cycle [µs]"):
            table.add_column(col, justify="right")
        j, lat = t["jitter_us"], t["latency_us"]
        table.add_row(
            t["time_mode"], f"{t['rate_hz']:g}", f"{t['achieved_rate_hz']:.1f}", str(t["overruns"]),
            f"{j['p50']:.0f} / {j['p99']:.0f} / {j['max']:.0f}", f"{lat['p50']:.0f} / {lat['p99']:.0f}", f"{t['cpu_us_per_cycle']:.0f}",
        )
        console.print(table)
    for key in ("fault", "log"):
        if summary.get(key):
            console.print(f"{key}: {summary[key]}")
    if summary.get("figures"):
        console.print("figures: " + ", ".join(summary["figures"]))


# ------------------------------------------------------------------ demo


def cmd_demo(args: argparse.Namespace) -> int:
    """Hub, virtual drives and controller as three processes on loopback, then the summary."""
    from spray_hil.runtime import rig

    cfg = resolve_config(args.config)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    common = ["--config", args.config] if args.config else []
    faults = ["--faults", args.faults] if args.faults else []
    console = Console(stderr=True)
    layout = args.layout or rig.default_layout(cfg)
    rig.check_layout(cfg, layout)
    attached = layout == "attached"
    with rig.hub_and_drives(args.time_mode, ["--scenario", args.scenario, *common, *faults],
                            [*faults, *rig.hub_realtime_args(cfg, args.time_mode)],
                            attached=attached) as (hub, drives, port):
        log = out_dir / "demo.mcap"
        run_args = ["--scenario", args.scenario, "--controller", args.controller, "--duration", str(args.duration),
                    "--log", str(log), "--out", str(out_dir), *common]
        fallback = _demo_telemetry_port(cfg, args)
        if fallback is not None:
            if not args.json:
                console.print(f"spray-hil demo: telemetry's port {cfg.hil.telemetry.listen[0]} is taken (another demo "
                              f"running?); this one listens on {_LOOPBACK_TCP_PREFIX}{fallback}")
            args.telemetry_port = fallback
        if args.telemetry_port is not None:
            run_args += ["--telemetry-port", str(args.telemetry_port)]
        if args.foxglove is not None:
            run_args += ["--foxglove", str(args.foxglove), "--foxglove-host", args.foxglove_host]
        if not args.json:
            where = "hub with the virtual drives on its bus" if attached else "hub and virtual drives"
            console.print(f"[bold]spray-hil demo[/]: {where} on 127.0.0.1:{port}, controller "
                          f"({args.controller}, {args.scenario}, {args.duration:g} s, {args.time_mode}); "
                          f"{_viewer_hint(cfg, args)}")
        with rig.start_controller(port, args.time_mode, *run_args) as ctrl:
            try:
                run = ctrl.wait(args.duration * 20 + 60)
            except SprayHilError:
                run = ctrl.stop()
    summary = rig.last_json(run.stdout)
    if not summary:
        raise SprayHilError(f"demo: the controller process printed no summary (exit {run.returncode}): {run.stderr.strip()[-800:]}")
    summary["bus"], summary["drives"] = rig.bus_summary(hub, drives, attached)
    summary["processes"] = {"controller_exit": run.returncode, "layout": layout}
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        _print_summary(summary, cfg, "HIL demo")
        bus = summary.get("bus") or {}
        ch = (bus.get("channels") or {}).get("can0", {})
        if ch:
            Console().print(f"bus: {ch.get('frames_routed', 0)} frames routed, load {100 * ch.get('bus_load', 0):.1f} % of {bus.get('bitrate_bps', 0) / 1e6:g} Mbit/s")
    return 3 if summary.get("fault") else 0


# -------------------------------------------------------------- register


def _add_foxglove_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--foxglove", type=PORT, nargs="?", const=FOXGLOVE_DEFAULT_PORT, default=None, metavar="PORT",
                   help=bounded_help(f"serve the live view to Foxglove over WebSocket (default port "
                                     f"{FOXGLOVE_DEFAULT_PORT}; needs the extra spray-hil[foxglove]; "
                                     "layout configs/foxglove/spray-hil.json)", PORT))
    p.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address the Foxglove server binds (default 127.0.0.1: this machine only)")


def _add_layout_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--layout", choices=("attached", "separate"),
                   help="attached (default for the protocol-2 drives): the virtual drives on the hub's own bus in "
                        "one process, one hop less per cycle; separate: hub and drives as two processes")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="the real-time controller against the configured drives")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--scenario", choices=SCENARIOS, default="straight")
    p.add_argument("--controller", choices=CONTROLLERS, default="ssmc")
    p.add_argument("--seed", type=SEED, help=bounded_help("disturbance seed (overrides the config)", SEED))
    p.add_argument("--duration", type=RUN_DURATION_S, metavar="S", default=0.0,
                   help=bounded_help("run length in seconds; 0 or omitted: until SIGINT/SIGTERM or the end of the "
                                     "trajectory (rows ends after its last row; straight, circle and curve go on). "
                                     "Memory stays bounded: metrics are streamed, figures show the last "
                                     "hil.loop.trace_window_s, the MCAP log is the full record", RUN_DURATION_S))
    p.add_argument("--json", action="store_true")
    p.add_argument("--log", metavar="FILE", help="MCAP flight record (default out/run/<robot>-<time>.mcap)")
    p.add_argument("--no-log", action="store_true")
    p.add_argument("--out", metavar="DIR", help="write figures here")
    p.add_argument("--telemetry-port", type=PORT, metavar="PORT", help=bounded_help("Zenoh listen port on 127.0.0.1", PORT))
    p.add_argument("--no-telemetry", action="store_true")
    _add_foxglove_args(p)
    p.add_argument("--supervise", action="store_true",
                   help="stay up after a safety stop or a lost bus: reconnect with backoff, keep the drives "
                        "disabled, resume only on SIGUSR1 (kill -USR1 PID); SIGTERM ends with the summary")
    add_bus_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="hub + virtual drives + controller on loopback, then a summary")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--scenario", choices=SCENARIOS, default="straight")
    p.add_argument("--controller", choices=CONTROLLERS, default="ssmc")
    p.add_argument("--duration", type=DEMO_DURATION_S, default=DEMO_DEFAULT_S, metavar="S",
                   help=bounded_help(f"run length in seconds (default {DEMO_DEFAULT_S:g})", DEMO_DURATION_S))
    # lockstep by default: the same frames over the same processes, reproducible on any machine however
    # loaded; --time-mode realtime runs the loop on the wall clock (see `spray-hil bench hil`)
    p.add_argument("--time-mode", choices=TIME_MODES, default="lockstep")
    p.add_argument("--faults", metavar="FILE|NAME", help="run the demo under a fault script: a file or a built-in name (realistic, harsh)")
    p.add_argument("--telemetry-port", type=PORT, metavar="PORT", help=bounded_help("Zenoh listen port on 127.0.0.1", PORT))
    _add_foxglove_args(p)
    p.add_argument("--out", default="out/demo", metavar="DIR")
    p.add_argument("--json", action="store_true")
    _add_layout_arg(p)
    p.set_defaults(func=cmd_demo)
