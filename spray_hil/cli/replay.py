"""``spray-hil replay LOG.mcap``: the metrics and figures of a run, recomputed from its flight record.

The loop records one :class:`~spray_hil.state.LoopState` per cycle; the trace
rebuilt from them is the one the loop computed its metrics from, so a replay of
a complete log prints the same numbers the run printed. ``--can`` prints every
recorded frame in candump's log format instead. ``sim --log FILE`` writes the
same kind of file for an offline run (states only; there is no bus).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from spray_hil.cli.common import metrics_table
from spray_hil.config import Config, config_from_dict
from spray_hil.errors import SprayHilError
from spray_hil.metrics import RunTrace, compute_metrics, path_errors
from spray_hil.state import SCHEMA_VERSION, LoopState, WheelState
from spray_hil.trajectories import make_trajectory


def trace_from_states(states: tuple[LoopState, ...] | list[LoopState]) -> RunTrace:
    n = len(states)
    arr = np.array(
        [(s.t_ns * 1e-9, s.x_m, s.y_m, s.theta_rad, s.ref_x_m, s.ref_y_m, s.ref_theta_rad,
          s.left.voltage_v, s.right.voltage_v, s.left.current_a, s.right.current_a,
          s.left.sliding_s, s.right.sliding_s, s.left.motor_speed_rad_s, s.right.motor_speed_rad_s) for s in states],
        dtype=float,
    ).reshape(n, 15)
    return RunTrace(arr[:, 0], arr[:, 1:4], arr[:, 4:7], np.zeros(n), arr[:, 7:9], arr[:, 9:11], arr[:, 11:13], arr[:, 13:15])


def replay_metrics(log: Any) -> tuple[dict[str, Any], RunTrace, str]:
    if not log.states:
        raise SprayHilError(f"{log.path}: no state messages in the log")
    if not log.config or "config" not in log.config:
        raise SprayHilError(f"{log.path}: the log carries no run configuration")
    cfg = config_from_dict(log.config["config"], f"{log.path}: recorded config")
    scenario = log.config.get("scenario", log.states[0].scenario)
    trace = path_errors(trace_from_states(log.states), make_trajectory(scenario, cfg.scenario))
    metrics = compute_metrics(trace, cfg.scenario.settle_tolerance_m)
    return metrics, trace, scenario


def cmd_replay(args: argparse.Namespace) -> int:
    from spray_hil.runtime.logread import iter_candump, read_log

    path = Path(args.log)
    if not path.exists():
        raise SprayHilError(f"{path}: no such log file")
    log = read_log(path)
    if args.can:
        for line in iter_candump(log, args.channel):
            print(line)
        return 0
    metrics, trace, scenario = replay_metrics(log)
    controller = log.states[0].controller
    summary: dict[str, Any] = {"scenario": scenario, "controller": controller, **metrics,
                               "states": len(log.states), "frames": len(log.frames), "faults": [f.reason for f in log.faults],
                               "truncated": log.truncated}
    if args.out:
        from spray_hil.cli.figures import plot_run

        summary["figures"] = [str(f) for f in plot_run(trace, f"replay {scenario} / {controller}", Path(args.out), _unit(log))]
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        from rich.console import Console

        console = Console()
        console.print(metrics_table([summary], f"replay of {path.name}: {scenario}", _unit(log)))
        console.print(f"{len(log.states)} states, {len(log.frames)} CAN frames, {len(log.faults)} faults"
                      + (" — log truncated (recovered up to its last complete chunk)" if log.truncated else ""))
        for f in log.faults:
            console.print(f"fault at {f.t_ns / 1e9:.3f} s from {f.source}: {f.reason}")
    return 0


def write_sim_log(path: Path, res: Any, cfg: Config) -> None:
    """Record an offline run as a flight log (states only)."""
    from spray_hil.runtime.recorder import FlightRecorder

    path.parent.mkdir(parents=True, exist_ok=True)
    tr = res.trace
    wheel_per_motor = 1.0 / cfg.drive.gear_ratio
    nan = math.nan
    from spray_hil.resources import dbc_text

    dbc = dbc_text()
    # the whole run is logged at once: wait for the writer rather than drop
    with FlightRecorder(path, config_json={"scenario": res.scenario, "config": cfg.model_dump(mode="json")}, dbc_text=dbc, on_full="wait",
                        time_mode="lockstep") as rec:
        for k in range(tr.t_s.size):
            wheels = [
                WheelState(
                    motor_angle_rad=nan, wheel_angle_rad=nan, motor_speed_rad_s=float(tr.motor_speed_rad_s[k, i]),
                    wheel_speed_rad_s=float(tr.motor_speed_rad_s[k, i]) * wheel_per_motor,
                    desired_motor_angle_rad=nan, error_rad=nan, error_rate_rad_s=nan, error_accel_rad_s2=nan,
                    sliding_s=float(tr.sliding_s[k, i]), voltage_v=float(tr.voltage_v[k, i]),
                    current_a=float(tr.current_a[k, i]), drive_state="SIMULATED", fault_flags=0)
                for i in (0, 1)
            ]
            p, r = tr.pose[k], tr.reference[k]
            rec.log_state(LoopState(
                schema_version=SCHEMA_VERSION, robot=cfg.robot.name, t_ns=round(float(tr.t_s[k]) * 1e9), cycle=k,
                controller=res.controller, scenario=res.scenario,
                ref_x_m=float(r[0]), ref_y_m=float(r[1]), ref_theta_rad=float(r[2]),
                x_m=float(p[0]), y_m=float(p[1]), theta_rad=float(p[2]),
                err_x_m=nan, err_y_m=nan, err_theta_rad=nan, position_error_m=math.hypot(r[0] - p[0], r[1] - p[1]),
                left=wheels[0], right=wheels[1], period_ns=cfg.controller.period_ns,
                jitter_ns=0, latency_ns=0, compute_ns=0, overruns=0, safe_state=False, fault="",
            ))


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="metrics and figures from an MCAP flight record; --can prints its frames")
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", metavar="DIR", help="write figures here")
    p.add_argument("--can", action="store_true", help="print the CAN frames in candump log format")
    p.add_argument("--channel", default="can0", help="channel name for --can (default can0)")
    p.set_defaults(func=cmd_replay)


def _unit(log: Any) -> str:
    """The controller's output unit in the recorded run: A for ``drive.command: current``, else V."""
    recorded = (log.config or {}).get("config", {})
    return "A" if recorded.get("drive", {}).get("command") == "current" else "V"
