"""One sample with one controller: the offline loop on the drawn robot, and whether it failed.

The run is :func:`spray_hil.offline_kernel.run_offline_counted` (compiled when numba is
installed, otherwise the same source in pure Python: the same bits either way) on a
:class:`~spray_hil.plant.RobotPlant` built from the sample, with the nominal controller.

A run FAILS (docs/montecarlo.md) when

- it never settles: the position error is above ``scenario.settle_tolerance_m`` at the end;
- the drive's current limit is held too long: some wheel's |i| stays at or above
  ``current_share`` (98 %) of ``drive.current_limit_a`` for more than ``current_hold_s``
  (1 s) without a break — a 70 W drive's peak current is a rating for seconds of
  acceleration, and a law that needs it longer is asking for more than the drive has;
- the controller produced a non-finite output (a cycle the loop flags and sends as 0 V),
  or the trace holds a non-finite value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from spray_hil import offline_kernel
from spray_hil.config import Config, ScenarioName
from spray_hil.config_base import Frozen
from spray_hil.controller import TrackingController
from spray_hil.metrics import RunTrace, compute_metrics, path_errors
from spray_hil.plant import RobotPlant
from spray_hil.plant_kernel import jit_available
from spray_hil.simulator import cycles_for
from spray_hil.study.sampling import Sample, sampled_plant
from spray_hil.trajectories import make_trajectory

# the reported metrics, in this order everywhere (tables, JSON, figures)
METRICS = ("rms_position_error_m", "settling_time_s", "control_total_variation_v_per_s", "peak_current_a")


class FailureRules(Frozen):
    """When a run counts as failed (module docstring)."""

    current_share: float = Field(0.98, gt=0, le=1, description="share of the current limit that counts as 'at the limit'")
    current_hold_s: float = Field(1.0, gt=0, description="longest time at the current limit that still passes")


@dataclass(frozen=True, slots=True)
class SampleOutcome:
    """The metrics of one (sample, controller) run and why it failed, if it did."""

    index: int
    controller: str
    rms_position_error_m: float
    settling_time_s: float  # +inf: never settled
    control_total_variation_v_per_s: float
    peak_current_a: float
    current_limit_held_s: float  # longest stretch at the current limit
    nonfinite_cycles: int
    failures: tuple[str, ...]  # "never settles", "current limit held", "non-finite output"

    @property
    def failed(self) -> bool:
        return bool(self.failures)


def longest_run_s(flags: NDArray[np.bool_], period_s: float) -> float:
    """Longest stretch of consecutive True cycles, in seconds."""
    if not flags.any():
        return 0.0
    padded = np.concatenate(([False], flags, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return float((edges[1::2] - edges[0::2]).max()) * period_s


def nominal_controller(cfg: Config, scenario: ScenarioName, kind: str) -> TrackingController:
    """The controller every sample of ``kind`` runs (its Riccati solution is the costly part: build it once
    and pass it to :func:`run_sample`; the kernel keeps its own copy of the state, ``reset`` restarts it)."""
    ctrl_cfg = cfg.with_controller(kind)  # type: ignore[arg-type]
    traj = make_trajectory(scenario, ctrl_cfg.scenario)
    return TrackingController(ctrl_cfg, traj, traj.initial_pose)


def run_sample(
    cfg: Config, scenario: ScenarioName, kind: str, sample: Sample, rules: FailureRules = FailureRules(),
    duration_s: float | None = None, ctrl: TrackingController | None = None,
) -> SampleOutcome:
    """Controller ``kind`` (nominal ``cfg``; ``ctrl`` from :func:`nominal_controller`) on the robot drawn as ``sample``."""
    if ctrl is None:
        ctrl = nominal_controller(cfg, scenario, kind)
    ctrl_cfg = ctrl.cfg
    traj = ctrl.trajectory
    plant_cfg, dist, motors = sampled_plant(ctrl_cfg, scenario, sample)
    period_s = ctrl_cfg.controller.period_ns * 1e-9
    compiled = jit_available()
    plant = RobotPlant(plant_cfg, dist, traj.initial_pose, period_s, seed=sample.disturbance_seed, jit=compiled, motors=motors)
    ctrl.reset(plant.encoder_counts())
    n = cycles_for(ctrl_cfg, duration_s)
    a, nonfinite = offline_kernel.run_offline_counted(ctrl, plant, traj, n, compiled=compiled)
    tolerance = ctrl_cfg.scenario.settle_tolerance_m
    # the path error matters to the reported metrics only when the position never settles
    # (compute_metrics then measures from the path's settling); elsewhere skip its per-point loop
    trace = RunTrace(a[:, 0], a[:, 1:4], a[:, 4:7], np.full(n, np.nan), a[:, 8:10], a[:, 10:12], a[:, 12:14], a[:, 14:16])
    m = compute_metrics(trace, tolerance)
    if m["settling_time_s"] is None:
        vectorized = getattr(traj, "path_distances", None)
        trace = replace(trace, path_error_m=vectorized(a[:, 1], a[:, 2])) if vectorized else path_errors(trace, traj)
        m = compute_metrics(trace, tolerance)
    at_limit = np.abs(trace.current_a).max(axis=1) >= rules.current_share * plant_cfg.drive.current_limit_a
    held = longest_run_s(at_limit, period_s)
    failures = []
    settle = m["settling_time_s"]
    if settle is None:
        failures.append("never settles")
    if held > rules.current_hold_s:
        failures.append("current limit held")
    if nonfinite or not np.isfinite(a).all():
        failures.append("non-finite output")
    return SampleOutcome(
        sample.index, kind, _finite_or_nan(m["rms_position_error_m"]), math.inf if settle is None else float(settle),
        _finite_or_nan(m["control_total_variation_v_per_s"]), _finite_or_nan(m["peak_current_a"]), held, nonfinite,
        tuple(failures),
    )


def _finite_or_nan(v: float | None) -> float:
    return float(v) if v is not None and math.isfinite(v) else math.nan
