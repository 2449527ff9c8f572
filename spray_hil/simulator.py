"""Offline closed-loop simulator: the controller and the plant, no bus.

It runs exactly what the HIL loop runs, in the same order (docs/design.md §1):
at cycle k the plant's encoder counts at t_k go to
:meth:`~spray_hil.controller.TrackingController.step`; the plant then advances
over [t_k, t_{k+1}) with the voltage committed in cycle k−1 (the synchronous
drive semantics). A lockstep HIL run therefore reproduces this loop.

With ``drive.command: current`` the controller's output is a current target and the drives are
CiA 402 drives in CST: it is encoded as the RPDO carries it (target torque in per mille of the
rated torque, :func:`spray_hil.cia402.target_torque_per_mille`, as the driver does) and the
drive's current loop turns it into the mean motor voltage for the period
(:func:`spray_hil.cia402.cst_output_v`, as the virtual drive does), from the motor's current and
speed at the SYNC. The compiled kernel covers only the voltage drive; this runs the Python loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from spray_hil.cia402 import CST_TRACK, cst_drive_of, cst_output_v, max_torque_per_mille, target_torque_per_mille
from spray_hil.config import Config, ScenarioName
from spray_hil.controller import TrackingController
from spray_hil.metrics import RunTrace, compute_metrics, path_errors
from spray_hil import offline_kernel
from spray_hil.errors import ConfigError
from spray_hil.plant import RobotPlant
from spray_hil.plant_kernel import jit_available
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
    cfg: Config, scenario: ScenarioName, duration_s: float | None = None, progress: ProgressFn | None = None,
    kernel: bool | None = None,
) -> SimResult:
    """One offline closed loop.

    ``kernel``: run the loop as one compiled kernel (:mod:`spray_hil.offline_kernel`, the same
    functions, the same bits); None: when numba is installed and the kernel covers the
    controller kind; False: the Python loop below.
    """
    traj = make_trajectory(scenario, cfg.scenario)
    period_ns = cfg.controller.period_ns
    use_kernel = (offline_kernel.supports(cfg.controller.kind, traj, cfg.drive.command) and kernel is not False
                  and jit_available())
    if kernel and not use_kernel:
        raise ConfigError(f"simulate(kernel=True): no compiled kernel for controller {cfg.controller.kind!r} "
                          f"with drive.command {cfg.drive.command!r} (or numba missing)")
    plant = RobotPlant(cfg, cfg.disturbance_for(scenario), traj.initial_pose, period_ns * 1e-9, jit=True if use_kernel else None)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    n = cycles_for(cfg, duration_s)
    if use_kernel:
        a = offline_kernel.run_offline(ctrl, plant, traj, n, progress)
        if progress is not None:
            progress(n, n)
        raw = RunTrace(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7], a[:, 8:10], a[:, 10:12], a[:, 12:14], a[:, 14:16])
        vectorized = getattr(traj, "path_distances", None)
        if vectorized is not None:
            trace = replace(raw, path_error_m=vectorized(raw.pose[:, 0], raw.pose[:, 1]))
        else:
            trace = path_errors(raw, traj)
        return SimResult(scenario, cfg.controller.kind, trace, compute_metrics(trace, cfg.scenario.settle_tolerance_m))
    rec = TraceRecorder(n)
    u_active = (0.0, 0.0)
    front = _CstFrontEnd(cfg, plant) if cfg.drive.command == "current" else None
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
        if front is None:
            plant.step(*u_active)
        else:
            plant.step(*front.voltages(u_active, plant))
        u_active = out.voltage_v
        if progress is not None and k % every == 0:
            progress(k, n)
    if progress is not None:
        progress(n, n)
    trace = path_errors(rec.trace(), traj)
    return SimResult(scenario, cfg.controller.kind, trace, compute_metrics(trace, cfg.scenario.settle_tolerance_m))


class _CstFrontEnd:
    """Two CiA 402 drives in CST between the controller's current targets and the plant."""

    def __init__(self, cfg: Config, plant: RobotPlant) -> None:
        # what the driver writes to 0x6072 and reads back from 0x6076 (the virtual drive reports it)
        self.max_per_mille = pm = max_torque_per_mille(cfg.hil.cia402, cfg.drive.current_limit_a)
        # each drive's current loop on its own motor, as the virtual drive builds it
        self.drives = (cst_drive_of(cfg, pm, plant.motors[0]), cst_drive_of(cfg, pm, plant.motors[1]))

    def voltages(self, current_targets_a: tuple[float, float], plant: RobotPlant) -> tuple[float, float]:
        """The voltages over the period from this SYNC, for the targets sent before it."""
        x = plant.x
        out = []
        for i, target in enumerate(current_targets_a):
            d = self.drives[i]
            raw = target_torque_per_mille(target, d.rated_torque_n_m, d.torque_constant_n_m_per_a, self.max_per_mille)
            out.append(cst_output_v(d, CST_TRACK, raw, float(x[4 + i]), float(x[2 + i])))
        return out[0], out[1]
