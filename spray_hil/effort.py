"""Effort against error: a law's gain scale, and the (error, effort) point of a run.

docs/results.md answers "better at what price" with one front per law and scenario:
the law's tuned parameters scaled by a gain scale g, each run reduced to a tracking
error and two efforts. What g scales, per law (g = 1 is the configured law):

- ``ssmc``, ``ssmc-paper`` and ``smc``: every pole of the nominal error dynamics by g,
  i.e. the surface s = ë + c1·ė + c2·e with c1·g, c2·g² (ζ kept, ωn·g) and the
  reaching part with it: κ·g (SSMC: (s² + c1·s + c2)(s + κ)), β·g (sgn-SMC).
- ``pid``: every feedback gain by g (kp, ki, kd), the D-filter kept.
- ``fuzzy``: the same small-signal gains by g — the input scales E and DE divided by g,
  the integral gain Ki times g; the output scale U stays the voltage limit.

The error is the RMS position error over the whole run (approach included: it is what a
higher gain buys), the efforts the control total variation (spray_hil/metrics.py) and the
RMS motor current of both wheels (what heats the 70 W motors).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from spray_hil.config import Config, LawName
from spray_hil.errors import ConfigError
from spray_hil.metrics import RunTrace

GAIN_SCALES: tuple[float, ...] = (0.25, 0.4, 0.63, 1.0, 1.6, 2.5, 4.0)


def scaled_overrides(cfg: Config, law: LawName, scale: float) -> dict[str, Any]:
    """Controller overrides that run ``law`` (as :meth:`Config.with_law` builds it) at gain scale ``scale``."""
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"gain scale: must be a positive number, got {scale!r}")
    c = cfg.with_law(law).controller
    g = scale
    if law in ("ssmc", "ssmc-paper"):
        p = c.ssmc
        return {"ssmc": {**p.model_dump(), "c1": p.c1 * g, "c2": p.c2 * g * g, "reaching_rate_per_s": p.reaching_rate_per_s * g}}
    if law == "smc":
        q = c.smc
        return {"smc": {**q.model_dump(), "c1": q.c1 * g, "c2": q.c2 * g * g, "beta_v": q.beta_v * g}}
    if law == "pid":
        d = c.pid
        return {"pid": {**d.model_dump(), "kp_v_per_rad": d.kp_v_per_rad * g, "ki_v_per_rad_s": d.ki_v_per_rad_s * g,
                        "kd_v_s_per_rad": d.kd_v_s_per_rad * g}}
    if law == "fuzzy":
        f = c.fuzzy
        return {"fuzzy": {**f.model_dump(), "error_scale_rad": f.error_scale_rad / g, "rate_scale_rad_s": f.rate_scale_rad_s / g,
                          "integral_gain_v_per_rad_s": f.integral_gain_v_per_rad_s * g}}
    raise ConfigError(f"gain scale: unknown law {law!r}")


@dataclass(frozen=True)
class EffortPoint:
    """One run on a front: its error and its efforts (SI units)."""

    law: str
    scale: float
    rms_error_m: float  # position error, whole run
    total_variation_v_per_s: float
    rms_current_a: float
    peak_current_a: float

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.rms_error_m, self.total_variation_v_per_s, self.rms_current_a))


def rms_current_a(trace: RunTrace) -> float:
    """RMS of both wheels' motor currents over the run."""
    return float(np.sqrt(np.mean(np.square(trace.current_a)))) if trace.current_a.size else math.nan


def effort_point(law: str, scale: float, trace: RunTrace, metrics: dict[str, Any]) -> EffortPoint:
    err = np.hypot(trace.pose[:, 0] - trace.reference[:, 0], trace.pose[:, 1] - trace.reference[:, 1])
    rms = float(np.sqrt(np.mean(np.square(err)))) if err.size else math.nan
    return EffortPoint(law, scale, rms, float(metrics["control_total_variation_v_per_s"]), rms_current_a(trace),
                       float(metrics["peak_current_a"]))


def dominates(a: EffortPoint, b: EffortPoint) -> bool:
    """a is no worse than b in error and both efforts, and strictly better in one."""
    pa = (a.rms_error_m, a.total_variation_v_per_s, a.rms_current_a)
    pb = (b.rms_error_m, b.total_variation_v_per_s, b.rms_current_a)
    return a.finite and all(x <= y for x, y in zip(pa, pb)) and any(x < y for x, y in zip(pa, pb))


def dominating(point: EffortPoint, others: Sequence[EffortPoint]) -> list[EffortPoint]:
    """The points of ``others`` that dominate ``point``."""
    return [o for o in others if dominates(o, point)]
