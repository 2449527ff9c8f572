"""Offline closed-loop simulator: the controller and the plant, no bus.

It runs exactly what the HIL loop runs, in the same order (docs/design.md §1):
at cycle k the plant's encoder counts at t_k go to
:meth:`~spray_hil.controller.TrackingController.step`; the plant then advances
over [t_k, t_{k+1}) with the voltage committed in cycle k−1 (the synchronous
drive semantics). A lockstep HIL run therefore reproduces this loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from spray_hil.config import Config, ScenarioName
from spray_hil.controller import TrackingController
from spray_hil.metrics import RunTrace, compute_metrics, path_errors
from spray_hil.plant import RobotPlant
from spray_hil.trace import TraceRecorder
from spray_hil.trajectories import make_trajectory

ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class SimResult:
    scenario: str
    controller: str
    trace: RunTrace
    metrics: dict[str, Any]


def cycles_for(cfg: Config, duration_s: float | None = None) -> int:
    d = cfg.scenario.duration_s if duration_s is None else duration_s
    return int(round(d * cfg.controller.rate_hz))


def simulate(
    cfg: Config, scenario: ScenarioName, duration_s: float | None = None, progress: ProgressFn | None = None
) -> SimResult:
    traj = make_trajectory(scenario, cfg.scenario)
    period_ns = cfg.controller.period_ns
    plant = RobotPlant(cfg, cfg.disturbance_for(scenario), traj.initial_pose, period_ns * 1e-9)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    n = cycles_for(cfg, duration_s)
    rec = TraceRecorder(n)
    u_active = (0.0, 0.0)
    every = max(1, n // 100)
    for k in range(n):
        t_ns = k * period_ns
        out = ctrl.step(t_ns, plant.encoder_counts())
        t_s = t_ns * 1e-9
        r = traj.sample(t_s)
        p = plant.pose
        rec.add(
            t_s, (p.x_m, p.y_m, p.theta_rad), (r.x_m, r.y_m, r.theta_rad), 0.0,
            out.voltage_v, plant.currents_a(), (out.left.sliding_s, out.right.sliding_s),
            (float(plant.x[2]), float(plant.x[3])),
        )
        plant.step(*u_active)
        u_active = out.voltage_v
        if progress is not None and k % every == 0:
            progress(k, n)
    if progress is not None:
        progress(n, n)
    trace = path_errors(rec.trace(), traj)
    return SimResult(scenario, cfg.controller.kind, trace, compute_metrics(trace, cfg.scenario.settle_tolerance_m))
