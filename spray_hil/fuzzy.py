"""Fuzzy baseline: a Mamdani fuzzy PD(+I) on the motor-angle error, as in the paper's comparison.

The paper compares its SSMC with fuzzy controllers on the deviation and the
deviation rate (its refs. [3]–[5]; [5] is a fuzzy-PID). spray-hil's fuzzy law, one
per wheel::

    x = sat(e / E),   y = sat(ė / DE)           E = error_scale_rad, DE = rate_scale_rad_s
    u = U · F(x, y)  +  Ki·∫e dt  [+ u_ff]       U = output_scale_v, Ki = integral_gain_v_per_rad_s

with e = θd − θ̂, ė = θd′ − θ̂′ (observer speed, as for the PID), sat() clipping
to [−1, 1] (inputs beyond the universe belong fully to NB/PB).

Membership functions (inputs and output): seven triangles of half-width 1/3
centred at c_k = k/3, k = −3 … 3::

    label   NB    NM    NS    ZE    PS    PM    PB
    c_k     −1   −2/3  −1/3    0   +1/3  +2/3   +1

μ_k(v) = max(0, 1 − 3·|v − c_k|). Inputs are clipped to [−1, 1] first, so NB and
PB act as shoulders. The output universe is [−4/3, 4/3] so that the outer
output triangles are whole: PB alone defuzzifies to exactly +1 and U is the
largest voltage the fuzzy part can ask for.

Rule base: the standard 49-rule diagonal table "IF x is A_i AND y is B_j THEN
u is C_clamp(i+j)" (i, j, indices −3 … 3, clamp to [−3, 3])::

    y \\ x |  NB  NM  NS  ZE  PS  PM  PB
    -------+----------------------------
      PB   |  ZE  PS  PM  PB  PB  PB  PB
      PM   |  NS  ZE  PS  PM  PB  PB  PB
      PS   |  NM  NS  ZE  PS  PM  PB  PB
      ZE   |  NB  NM  NS  ZE  PS  PM  PB
      NS   |  NB  NB  NM  NS  ZE  PS  PM
      NM   |  NB  NB  NB  NM  NS  ZE  PS
      NB   |  NB  NB  NB  NB  NM  NS  ZE

Inference: AND = min, rule aggregation = max, implication = min (clipping),
centroid defuzzification. F is odd (F(−x, −y) = −F(x, y)), symmetric
(F(x, y) = F(y, x)), F(0, 0) = 0, F(±1, ±1) = ±1 and F(c_i, c_j) = c_clamp(i+j) at
the centres; it increases strictly along the diagonal, and off it is monotone in
each input up to dips below 1 % of U (a known artefact of min–max–centroid
inference). Between centres F ≈ x + y on the secant (the slope at the origin is
≈ 1.4), so the small-signal law is a PD with kp ≈ U/E, kd ≈ U/DE — the tuning
tool starts from there. The surface is computed once per process on a 121×121
grid (step 1/60, every MF breakpoint on the grid) and bilinearly interpolated at
run time: a call costs a few microseconds in pure Python.

Integral term (Ki > 0): conditional-integration anti-windup through
:meth:`FuzzyController.applied`, the same as the PID's.

Feed-forward (``fuzzy.feedforward``): u_ff = (A3·θd′ + A2·θd″ + A1·θd‴)/C, the
nominal model's inverse along the reference. The fuzzy controllers the paper
cites have NO plant model — that is their selling point ("does not require the
accurate mathematical model") and the source of the steady-state error the paper
reports. The faithful baseline therefore runs with feedforward OFF (set
``fuzzy.feedforward: false`` in the configs); the integral term, which the cited
fuzzy-PID has, is what removes the steady-state error. docs/tuning.md also
reports the tuned fuzzy law WITH feed-forward, so a reader sees how much of the
gap is the model rather than the control law.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from spray_hil.config import ControllerConfig
from spray_hil.observer import WheelModel
from spray_hil.pid import IntegralFeedbackLaw

LABELS: tuple[str, ...] = ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")
CENTRES: tuple[float, ...] = tuple(k / 3.0 for k in range(-3, 4))
_HALF_WIDTH = 1.0 / 3.0
GRID_POINTS = 121  # step 1/60: the breakpoints k/3 are grid points
_OUTPUT_POINTS = 801  # output universe [−4/3, 4/3], step 1/300 (centroid error < 1e-5)


def rule_output(i: int, j: int) -> int:
    """Output label index (0 … 6) of the rule for input label indices i (x) and j (y), 0 … 6."""
    if not (0 <= i < 7 and 0 <= j < 7):
        raise ValueError(f"rule_output: label indices must be in 0..6, got ({i}, {j})")
    return min(max(i + j - 3, 0), 6)


def memberships(v: float) -> tuple[float, ...]:
    """μ of the seven labels at v (clipped to [−1, 1])."""
    v = min(max(v, -1.0), 1.0)
    return tuple(max(0.0, 1.0 - abs(v - c) / _HALF_WIDTH) for c in CENTRES)


def _centroids(x: float, ys: np.ndarray) -> np.ndarray:
    """Mamdani min–max–centroid output for one x and a vector of y (the reference inference)."""
    mu_x = np.array(memberships(x))
    ys = np.clip(ys, -1.0, 1.0)
    mu_y = np.maximum(0.0, 1.0 - np.abs(ys[:, None] - np.array(CENTRES)[None, :]) / _HALF_WIDTH)  # (n, 7)
    strength = np.zeros((ys.size, 7))
    for i in range(7):
        for j in range(7):
            k = rule_output(i, j)
            strength[:, k] = np.maximum(strength[:, k], np.minimum(mu_x[i], mu_y[:, j]))
    universe = np.linspace(-4.0 / 3.0, 4.0 / 3.0, _OUTPUT_POINTS)
    mu_out = np.maximum(0.0, 1.0 - np.abs(universe[:, None] - np.array(CENTRES)[None, :]) / _HALF_WIDTH)  # (m, 7)
    aggregated = np.zeros((ys.size, universe.size))
    for k in range(7):  # clip each output set at its firing strength, aggregate by max
        np.maximum(aggregated, np.minimum(strength[:, k : k + 1], mu_out[None, :, k]), out=aggregated)
    area = aggregated.sum(axis=1)
    # every point of the clipped input square fires at least one rule, so area > 0
    return (aggregated @ universe) / area


def infer(x: float, y: float) -> float:
    """F(x, y) by full Mamdani inference (slow; the lookup surface is built from it)."""
    return float(_centroids(x, np.array([y]))[0])


@functools.lru_cache(maxsize=1)
def surface() -> tuple[float, ...]:
    """F on the GRID_POINTS² grid over [−1, 1]², row-major in x (computed once per process)."""
    axis = np.linspace(-1.0, 1.0, GRID_POINTS)
    table = np.array([_centroids(float(x), axis) for x in axis])
    # average out floating-point asymmetry: odd and symmetric to rounding
    table = 0.25 * (table + table.T - table[::-1, ::-1] - table[::-1, ::-1].T)
    return tuple(float(v) for v in table.ravel())


def lookup(table: Sequence[float], x: float, y: float) -> float:
    """Bilinear interpolation of the surface at (x, y), inputs clipped to [−1, 1]; NaN in, NaN out."""
    if math.isnan(x) or math.isnan(y):
        # clipping would keep the NaN and int() refuse it; the controller flags a non-finite output
        return math.nan
    n1 = GRID_POINTS - 1
    gx = (min(max(x, -1.0), 1.0) + 1.0) * 0.5 * n1
    gy = (min(max(y, -1.0), 1.0) + 1.0) * 0.5 * n1
    i = min(int(gx), n1 - 1)
    j = min(int(gy), n1 - 1)
    fx, fy = gx - i, gy - j
    row, nxt = i * GRID_POINTS + j, (i + 1) * GRID_POINTS + j
    return (1.0 - fx) * ((1.0 - fy) * table[row] + fy * table[row + 1]) + fx * ((1.0 - fy) * table[nxt] + fy * table[nxt + 1])


def fuzzy_feedback_of(e: float, de: float, table: Sequence[float], inv_e: float, inv_de: float, output_scale_v: float) -> float:
    """U·F(e/E, ė/DE) on plain floats (the class below and the compiled offline loop call it)."""
    return output_scale_v * lookup(table, e * inv_e, de * inv_de)


class FuzzyController(IntegralFeedbackLaw):
    """Mamdani fuzzy PD on (e/E, ė/DE) with optional integral and optional model feed-forward."""

    kind = "fuzzy"

    def __init__(self, model: WheelModel, cfg: ControllerConfig) -> None:
        super().__init__(model, cfg)
        p = cfg.fuzzy
        self._inv_e = 1.0 / p.error_scale_rad
        self._inv_de = 1.0 / p.rate_scale_rad_s
        self.output_scale_v = p.output_scale_v
        self._table = surface()
        self._setup(p.integral_gain_v_per_rad_s, p.feedforward)

    def _feedback(self, e: float, de: float) -> float:
        return fuzzy_feedback_of(e, de, self._table, self._inv_e, self._inv_de, self.output_scale_v)
