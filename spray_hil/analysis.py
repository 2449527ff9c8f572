"""Stability of the sampled-data wheel loop: eigenvalues of the linearized closed loop.

Design notes §3.2 asks for numerical evidence that the realized control law is
stable at the configured rate, and that the paper's law taken literally is not.
This module linearizes the loop *as the code runs it* — the same observer, the
same one-period command delay, the same law objects — by finite differences of
one control cycle around rest, with a zero reference (θd ≡ 0), no quantization
and no saturation. The plant is the exact ZOH discretization of eq. 17 for the
controller's nominal drive model, optionally with the right motor's constants
perturbed (:func:`spray_hil.plant.mismatched_motor`) to check robustness.

Loop state: plant [θ, θ′, θ″], observer [θ̂, θ̂′, θ̂″, d̂], the two committed
voltages (the one acting now and the one sent for the next period), and any
internal state of the law. Stable ⇔ spectral radius < 1.

For the literal law (:class:`~spray_hil.sliding_mode.LiteralSmoothSlidingMode`)
the most favourable case is analysed too: the true state measured perfectly at
each sample and the voltage applied at once (no observer, no delay).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from spray_hil.config import COMPARED_LAWS, Config
from spray_hil.controller import law_class, nominal_wheel_model
from spray_hil.motor import drive_coefficients, effective_inertia
from spray_hil.observer import WheelEstimate, WheelObserver, discretize
from spray_hil.plant import mismatched_motor
from spray_hil.wheel_law import WheelLaw, WheelReference

_ZERO_REF = WheelReference(0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LoopEigen:
    label: str
    rate_hz: float
    eigenvalues: NDArray[np.complex128]

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(self.eigenvalues)))

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    @property
    def verdict(self) -> str:
        """"yes", "NO", or "marginal" for a radius within 1e-6 of 1 (sgn-SMC's linear part: s(k+1) = s(k))."""
        r = self.spectral_radius
        return "marginal" if abs(r - 1.0) < 1e-6 else "yes" if r < 1.0 else "NO"


class _Loop:
    """One wheel's closed loop as a state vector and a one-cycle update."""

    def __init__(self, cfg: Config, kind: str, period_s: float, mismatch: float) -> None:
        self.model = nominal_wheel_model(cfg, period_s)
        self.law: WheelLaw = law_class(kind)(self.model, cfg.controller)
        self.observer = WheelObserver(self.model, cfg.controller.observer)
        plant_motor = mismatched_motor(cfg.motor, mismatch)
        inertia = effective_inertia(cfg) - cfg.motor.rotor_inertia_kg_m2 + plant_motor.rotor_inertia_kg_m2
        self.phi, self.gamma = discretize(drive_coefficients(cfg, plant_motor, inertia), period_s)
        self.n_law = len(self.law.get_state())
        self.size = 3 + 4 + 2 + self.n_law

    def step(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        plant, obs, u_last, u_active = x[0:3], x[3:7], float(x[7]), float(x[8])
        self.observer.set_state(tuple(obs))
        self.law.set_state(tuple(x[9:]))
        # the measurement is the angle itself, continuous: undo the observer's bin-centre offset
        counts = plant[0] * self.model.counts_per_rad - 0.5
        self.observer.update(counts, u_last)  # type: ignore[arg-type]
        pred = self.observer.predict(u_active)
        u_new = self.law.voltage(_ZERO_REF, pred).voltage_v
        self.law.applied(u_new)
        plant_next = self.phi @ plant + self.gamma * u_active
        return np.concatenate([plant_next, self.observer.get_state(), [u_active, u_new], self.law.get_state()])


def _jacobian(step: "callable[[NDArray[np.float64]], NDArray[np.float64]]", size: int) -> NDArray[np.float64]:  # type: ignore[valid-type]
    base = step(np.zeros(size))
    jac = np.zeros((size, size))
    for j in range(size):
        # the loop is linear away from saturation; a unit-scale probe is exact up to rounding
        dx = np.zeros(size)
        dx[j] = 1e-3
        jac[:, j] = (step(dx) - base) / 1e-3
    return jac


def closed_loop_eigenvalues(
    cfg: Config, kind: str, rate_hz: float, mismatch: float = 0.0, name: str | None = None
) -> LoopEigen:
    """``name`` labels the loop (default: the kind), e.g. ``ssmc-paper`` for that variant."""
    loop = _Loop(cfg, kind, 1.0 / rate_hz, mismatch)
    name = kind if name is None else name
    label = name if mismatch == 0.0 else f"{name} (plant {mismatch:+.0%})"
    return LoopEigen(label, rate_hz, np.linalg.eigvals(_jacobian(loop.step, loop.size)))


def literal_ideal_eigenvalues(cfg: Config, rate_hz: float) -> LoopEigen:
    """Paper's eq. 20 with perfect state measurement and no delay: x(k+1) = (Φ + Γ·K)·x(k)."""
    model = nominal_wheel_model(cfg, 1.0 / rate_hz)
    law = law_class("ssmc-literal")(model, cfg.controller)
    phi, gamma = model.phi, model.gamma

    def step(x: NDArray[np.float64]) -> NDArray[np.float64]:
        u = law.voltage(_ZERO_REF, WheelEstimate(float(x[0]), float(x[1]), float(x[2]), 0.0)).voltage_v
        return phi @ x + gamma * u

    return LoopEigen("ssmc-literal (ideal: true state, no delay)", rate_hz, np.linalg.eigvals(_jacobian(step, 3)))


def analyze(
    cfg: Config, rates_hz: list[float] | None = None, mismatches: tuple[float, ...] = (-0.2, 0.2),
    laws: Sequence[str] | None = None,
) -> list[LoopEigen]:
    """Eigenvalues for every law of the comparison, the paper's literal law, and the mismatch cases.

    ``laws``: names of :data:`~spray_hil.config.COMPARED_LAWS` (default: all of them, the
    configured kind first); ``ssmc-paper`` is the ssmc law with the paper's surface
    (``controller.ssmc_paper``). sgn-SMC is analysed as its linear part, the discrete
    equivalent control with β = 0: the sgn term is a relay (no linearization exists at s = 0),
    so its loop has the eigenvalue 1 of s(k+1) = s(k) — it reaches the surface only by switching.
    """
    rates = rates_hz or [cfg.controller.rate_hz]
    kind = cfg.controller.kind if cfg.controller.kind != "ssmc-literal" else "ssmc"
    names = list(laws) if laws is not None else [kind] + [n for n in COMPARED_LAWS if n != kind]
    out: list[LoopEigen] = []
    for rate in rates:
        for name in names:
            vcfg = cfg.with_law(name)  # type: ignore[arg-type]
            law_kind = vcfg.controller.kind
            label = name
            if law_kind == "smc":
                c = vcfg.controller
                vcfg = vcfg.model_copy(update={"controller": c.model_copy(update={"smc": c.smc.model_copy(update={"beta_v": 0.0})})})
                label = "smc (β = 0: its linear part)"
            out.append(closed_loop_eigenvalues(vcfg, law_kind, rate, name=label))
            for m in mismatches:
                out.append(closed_loop_eigenvalues(vcfg, law_kind, rate, m, name=label))
        out.append(closed_loop_eigenvalues(cfg, "ssmc-literal", rate))
        out.append(literal_ideal_eigenvalues(cfg, rate))
    return out
