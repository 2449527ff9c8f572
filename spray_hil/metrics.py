"""Tracking metrics of a run, computed the same way for the simulator, HIL runs and replays.

Definitions (also in docs/results.md):

- position error: distance between the robot and the moving reference point.
- path error: distance between the robot and the reference path (for the
  straight line, the distance to the line y = 1).
- settling time: the first instant after which the position error stays below
  the tolerance (``scenario.settle_tolerance_m``, 3 cm by default) until the end
  of the run; ``None`` if the run ends outside it. ``path_settling_time_s``
  likewise for the path error.
- errors "after settling" are taken from the settling time on (from the path
  settling time if the position never settles, and over the last half of the run
  if neither does, so that a bad controller still gets a number).
- control total variation: Σ_k |u(k+1) − u(k)| of both wheels per second of run
  [V/s], the chattering measure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, slots=True)
class RunTrace:
    """Time series of a run, one row per control cycle (SI units)."""

    t_s: NDArray[np.float64]
    pose: NDArray[np.float64]  # (n, 3) actual x, y, θ at t_k
    reference: NDArray[np.float64]  # (n, 3) reference x, y, θ at t_k
    path_error_m: NDArray[np.float64]  # (n,)
    voltage_v: NDArray[np.float64]  # (n, 2) sent in cycle k
    current_a: NDArray[np.float64]  # (n, 2)
    sliding_s: NDArray[np.float64]  # (n, 2)
    motor_speed_rad_s: NDArray[np.float64]  # (n, 2)


class _HasPath(Protocol):
    def path_distance(self, x_m: float, y_m: float) -> float: ...


def path_errors(trace: RunTrace, trajectory: _HasPath) -> RunTrace:
    """The trace with its path error computed from the poses (kept off the control loop)."""
    dist = np.fromiter((trajectory.path_distance(float(x), float(y)) for x, y in trace.pose[:, :2]), float, trace.t_s.size)
    return replace(trace, path_error_m=dist)


def settling_index(error: NDArray[np.float64], tolerance: float) -> int | None:
    """Index from which ``error`` stays below ``tolerance``; None if it ends above."""
    above = np.nonzero(error >= tolerance)[0]
    if above.size == 0:
        return 0
    last = int(above[-1])
    return None if last + 1 >= error.size else last + 1


def _rms(x: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def compute_metrics(trace: RunTrace, tolerance_m: float) -> dict[str, float | None]:
    t = trace.t_s
    pos_err = np.hypot(trace.pose[:, 0] - trace.reference[:, 0], trace.pose[:, 1] - trace.reference[:, 1])
    head_err = wrap(trace.reference[:, 2] - trace.pose[:, 2])
    i_pos = settling_index(pos_err, tolerance_m)
    i_path = settling_index(trace.path_error_m, tolerance_m)
    start = i_pos if i_pos is not None else (i_path if i_path is not None else t.size // 2)
    duration = float(t[-1] - t[0]) if t.size > 1 else math.nan
    tv = float(np.abs(np.diff(trace.voltage_v, axis=0)).sum()) / duration if t.size > 1 else math.nan
    return {
        "settling_time_s": float(t[i_pos]) if i_pos is not None else None,
        "path_settling_time_s": float(t[i_path]) if i_path is not None else None,
        "rms_position_error_m": _rms(pos_err[start:]),
        "max_position_error_m": float(pos_err[start:].max()) if pos_err[start:].size else math.nan,
        "rms_path_error_m": _rms(trace.path_error_m[start:]),
        "rms_heading_error_rad": _rms(head_err[start:]),
        "final_position_error_m": float(pos_err[-1]),
        "control_total_variation_v_per_s": tv,
        "peak_voltage_v": float(np.abs(trace.voltage_v).max()),
        "peak_current_a": float(np.abs(trace.current_a).max()),
        "tolerance_m": tolerance_m,
    }
