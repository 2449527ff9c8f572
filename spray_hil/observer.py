"""Per-wheel state observer: angle, speed, acceleration and input disturbance from encoder counts.

Design notes §3.3: the sliding surface needs ė and ë, and differencing quantized
encoder counts twice is hopeless. The controller knows the voltages it applied
and the motor model, so a steady-state Kalman filter on the ZOH-discretized
model of eq. 17, augmented with an input-referred disturbance d (volts, a random
walk that absorbs load torque, friction, unmodelled body coupling and parameter
error), estimates z = [θ, θ′, θ″, d] from the angle alone:

    z(k+1) = F·z(k) + G·u(k),     y(k) = θ(k) + quantization noise

The measurement noise is the encoder's quantization variance q²/12. Measurements
are taken at the SYNC instants; a voltage computed in cycle k acts over
[t(k+1), t(k+2)) (one period of transport delay, see :mod:`spray_hil.controller`),
so the observer also provides the one-step prediction z(k+1|k) that the control
laws act on. A period without a measurement (lost feedback, a coasted period of the
real-time loop) is a prediction alone; the next measurement is corrected with the gain
for that gap (:func:`kalman_gains`), not the every-period one.

Sample times. In real time a SYNC leaves when the controller gets to it: a wake-up late by
half a period is a sample taken half a period off the grid, with the voltage before it held
that much longer. The observer propagates each measurement over the interval it actually
ended (the SYNCs' send times), from a table of the exact ZOH discretization at
:data:`INTERVAL_STEPS` steps a period (:func:`interval_table`, :func:`interval_index`), and
predicts to the time the next SYNC is expected to leave (the loop's wake-up plus its usual
delay to the write). On the grid (offline, lockstep, an
on-time SYNC) the row is the period's own, bit for bit; the gain stays the steady-state one.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from spray_hil.config import ObserverConfig
from spray_hil.motor import MotorCoefficients


@dataclass(frozen=True, slots=True)
class WheelModel:
    """The controller's nominal model of one drive, discretized at the control period."""

    coeffs: MotorCoefficients
    period_s: float
    phi: NDArray[np.float64]  # 3×3, x = [θ, θ′, θ″]
    gamma: NDArray[np.float64]  # 3
    counts_per_rad: float
    voltage_limit_v: float


def discretize(coeffs: MotorCoefficients, period_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact zero-order-hold discretization of eq. 17."""
    a, b = coeffs.state_matrices()
    aug = np.zeros((4, 4))
    aug[:3, :3] = a * period_s
    aug[:3, 3] = b * period_s
    e = scipy.linalg.expm(aug)
    return e[:3, :3].copy(), e[:3, 3].copy()


def make_wheel_model(coeffs: MotorCoefficients, period_s: float, counts_per_rev: int, voltage_limit_v: float) -> WheelModel:
    phi, gamma = discretize(coeffs, period_s)
    return WheelModel(coeffs, period_s, phi, gamma, counts_per_rev / (2.0 * math.pi), voltage_limit_v)


@dataclass(frozen=True, slots=True, init=False)
class WheelEstimate:
    """Estimated motor state at one instant; ``disturbance_v`` is input-referred."""

    angle_rad: float
    speed_rad_s: float
    accel_rad_s2: float
    disturbance_v: float

    def __init__(self, angle_rad: float, speed_rad_s: float, accel_rad_s2: float, disturbance_v: float) -> None:
        # four are built every control cycle: set the slots directly, the generated frozen
        # __init__ goes through object.__setattr__ per field at twice the cost
        _set_angle(self, angle_rad)
        _set_speed(self, speed_rad_s)
        _set_accel(self, accel_rad_s2)
        _set_disturbance(self, disturbance_v)


_set_angle, _set_speed, _set_accel, _set_disturbance = (
    WheelEstimate.__dict__[name].__set__ for name in ("angle_rad", "speed_rad_s", "accel_rad_s2", "disturbance_v")
)


#: a sample interval is resolved to 1/INTERVAL_STEPS of a period (3.9 µs at 1 kHz: a fifth of a count at
#: full speed; T/16 left 3 counts of noise, which the sliding surface amplified); the table holds
#: the intervals 0 … 2 periods (an interval needs a SYNC less than a period late after one on time:
#: a later one the loop coasts as a stall)
INTERVAL_STEPS = 256
NOMINAL_INTERVAL = INTERVAL_STEPS
N_INTERVALS = 2 * INTERVAL_STEPS + 1


def interval_index(change_ns: float, period_ns: float) -> int:
    """The :func:`interval_table` row of an interval one period plus ``change_ns`` long (nearest step, clamped).

    ``change_ns``: how much later the interval's ending sample was, against its start, than
    the grid (the change in the SYNCs' offsets). Plain float arithmetic (floor of x + ½), the same
    in the compiled controller.
    """
    i = math.floor((period_ns + change_ns) * INTERVAL_STEPS / period_ns + 0.5)
    if i < 1:
        return 1
    if i > 2 * INTERVAL_STEPS:
        return 2 * INTERVAL_STEPS
    return int(i)


def interval_table(model: WheelModel) -> tuple[tuple[float, ...], ...]:
    """Rows 0 … 2·INTERVAL_STEPS of [F | G] (flat, as ``observer_propagate`` takes it) for an interval
    of ``i / INTERVAL_STEPS`` periods; row :data:`NOMINAL_INTERVAL` is the model's own, bit for bit."""
    rows = list(_off_grid_rows(model.coeffs, model.period_s))
    rows[NOMINAL_INTERVAL] = flat_fg(model)
    return tuple(rows)


@functools.lru_cache(maxsize=16)
def _off_grid_rows(coeffs: MotorCoefficients, period_s: float) -> tuple[tuple[float, ...], ...]:
    # 513 matrix exponentials (≈ 40 ms): once per motor model and period, not per controller
    intervals_s = [period_s * i / INTERVAL_STEPS for i in range(N_INTERVALS)]
    # (augmented reads the matrices only: the model's encoder and limit do not matter here)
    return tuple(flat_fg(WheelModel(coeffs, t, *discretize(coeffs, t), 1.0, 0.0)) for t in intervals_s)


# Gains for a measurement after up to this many periods without one (coasted: lost feedback, a stall
# of the loop). A longer gap uses the last; the loop stops long before (max_stall_s, max_missed_feedback).
GAIN_HORIZON = 32


def kalman_gains(model: WheelModel, cfg: ObserverConfig, horizon: int = GAIN_HORIZON) -> NDArray[np.float64]:
    """Kalman gains by gap: row m−1 corrects a measurement m periods after the last one (row 0: every period).

    Row 0 is the steady-state (predictor-corrector) gain. The others carry the steady-state
    prior covariance (the posterior one period on) through the gap's further predictions without a
    measurement (P ← F·P·Fᵀ + Q) before the gain is formed, which is the Kalman filter's own treatment of the missing measurements of an
    isolated gap. One fixed gain for every gap over-trusts the prediction after a long one: its
    error map over m coasted periods, (I − K·H)·F^(m+1), has a spectral radius above 1 from three
    coasted periods on at 500 Hz (1.94; 3.72 at four), and the estimate then jumps or diverges on
    a loaded machine.
    """
    f, _ = augmented(model)
    t = model.period_s
    q = np.diag([0.0, 0.0, cfg.acceleration_std_rad_s3_per_sqrt_s**2 * t, cfg.disturbance_std_v_per_sqrt_s**2 * t])
    q[0, 0] = q[1, 1] = 1e-12  # keeps the Riccati equation well posed
    quantum = 1.0 / model.counts_per_rad
    r = quantum**2 / 12.0 + (cfg.extra_measurement_std_counts * quantum) ** 2
    h = np.array([[1.0, 0.0, 0.0, 0.0]])
    prior = scipy.linalg.solve_discrete_are(f.T, h.T, q, np.array([[r]]))
    gains = np.empty((horizon, 4))
    gains[0] = prior[:, 0] / (prior[0, 0] + r)
    p = prior
    for m in range(1, horizon):
        p = f @ p @ f.T + q
        gains[m] = p[:, 0] / (p[0, 0] + r)
    return gains


def augmented(model: WheelModel) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """F, G of z = [θ, θ′, θ″, d]: the disturbance enters where the voltage does."""
    f = np.eye(4)
    f[:3, :3] = model.phi
    f[:3, 3] = model.gamma
    g = np.zeros(4)
    g[:3] = model.gamma
    return f, g


def flat_fg(model: WheelModel) -> tuple[float, ...]:
    """Rows 0..2 of [F | G] (:func:`augmented`) as plain floats, as ``observer_propagate`` takes them."""
    f, g = augmented(model)
    return tuple(float(v) for i in range(3) for v in (*f[i], g[i]))


# The observer's per-cycle arithmetic on plain floats: WheelObserver and the compiled offline loop
# (spray_hil/offline_kernel.py) call the same two functions. ``fg`` is rows 0..2 of [F | G], flat
# (f00, f01, f02, f03, g0, f10, ...); ``gain`` the Kalman gain.


def observer_propagate(
    fg: tuple[float, ...], z0: float, z1: float, z2: float, z3: float, u: float
) -> tuple[float, float, float, float]:
    """F·z + G·u; the disturbance row of F is [0, 0, 0, 1] and that of G is 0, so d carries over."""
    f00, f01, f02, f03, g0, f10, f11, f12, f13, g1, f20, f21, f22, f23, g2 = fg
    return (
        f00 * z0 + f01 * z1 + f02 * z2 + f03 * z3 + g0 * u,
        f10 * z0 + f11 * z1 + f12 * z2 + f13 * z3 + g1 * u,
        f20 * z0 + f21 * z1 + f22 * z2 + f23 * z3 + g2 * u,
        z3,
    )


def observer_update(
    fg: tuple[float, ...], gain: tuple[float, ...], z0: float, z1: float, z2: float, z3: float,
    counts: int, rad_per_count: float, applied_v: float,
) -> tuple[float, float, float, float]:
    """Predict with the voltage applied over the last period, correct with the new count."""
    p0, p1, p2, p3 = observer_propagate(fg, z0, z1, z2, z3, applied_v)
    # bin centre: the encoder floors the angle
    innovation = (counts + 0.5) * rad_per_count - p0
    k0, k1, k2, k3 = gain
    return p0 + k0 * innovation, p1 + k1 * innovation, p2 + k2 * innovation, p3 + k3 * innovation


class WheelObserver:
    """Steady-state Kalman observer for one wheel, with gains by gap (all arithmetic on plain floats).

    The propagation is F·z + G·u written out: the disturbance row of F is
    [0, 0, 0, 1] and that of G is 0, so d carries over unchanged.
    """

    def __init__(self, model: WheelModel, cfg: ObserverConfig) -> None:
        # rows 0..2 of [F | G], flat: (f00, f01, f02, f03, g0, f10, ...); then by sample interval
        # (interval_index), the period's own at NOMINAL_INTERVAL
        self._fg = flat_fg(model)
        self.intervals = interval_table(model)
        # by gap (kalman_gains): a measurement after `gap` coasted periods is corrected with row `gap`
        self.gains: tuple[tuple[float, float, float, float], ...] = tuple(
            (float(k0), float(k1), float(k2), float(k3)) for k0, k1, k2, k3 in kalman_gains(model, cfg))
        self._last_gap = len(self.gains) - 1
        self.gap = 0  # periods coasted since the last measurement
        self._z = (0.0, 0.0, 0.0, 0.0)
        self._rad_per_count = 1.0 / model.counts_per_rad

    def reset(self, counts: int) -> None:
        self._z = ((counts + 0.5) * self._rad_per_count, 0.0, 0.0, 0.0)
        self.gap = 0

    def _propagate(self, u: float) -> tuple[float, float, float, float]:
        z0, z1, z2, z3 = self._z
        return observer_propagate(self._fg, z0, z1, z2, z3, u)

    def update(self, counts: int, applied_v: float, interval: int = NOMINAL_INTERVAL) -> WheelEstimate:
        """Predict with the voltage applied over the last period, correct with the new count.

        ``interval``: the :func:`interval_table` row of the time since the last sample (one period: the grid).
        """
        z0, z1, z2, z3 = self._z
        gap = self.gap
        gain = self.gains[gap if gap < self._last_gap else self._last_gap]
        self.gap = 0
        z = self._z = observer_update(self.intervals[interval], gain, z0, z1, z2, z3, counts, self._rad_per_count, applied_v)
        return WheelEstimate(z[0], z[1], z[2], z[3])

    def coast(self, applied_v: float) -> WheelEstimate:
        """Predict without a measurement (its feedback frame was lost, or the loop coasted the period)."""
        self.gap += 1
        z = self._z = self._propagate(applied_v)
        return WheelEstimate(z[0], z[1], z[2], z[3])

    def get_state(self) -> tuple[float, ...]:
        """z = [θ, θ′, θ″, d] (the gap since the last measurement is :attr:`gap`)."""
        return self._z

    def set_state(self, state: tuple[float, ...]) -> None:
        z0, z1, z2, z3 = (float(v) for v in state)
        self._z = (z0, z1, z2, z3)

    def estimate(self) -> WheelEstimate:
        z = self._z
        return WheelEstimate(z[0], z[1], z[2], z[3])

    def predict(self, applied_v: float, interval: int = NOMINAL_INTERVAL) -> WheelEstimate:
        """z(k+1|k) for the voltage that acts over the coming period (``interval``: until the next SYNC, as in :meth:`update`)."""
        z0, z1, z2, z3 = self._z
        z = observer_propagate(self.intervals[interval], z0, z1, z2, z3, applied_v)
        return WheelEstimate(z[0], z[1], z[2], z[3])
