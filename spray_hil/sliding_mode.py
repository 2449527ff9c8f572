"""Sliding mode control of one drive (paper §3.3): surface, equivalent control, reaching laws.

Sliding surface (eq. 14), with e = θd − θ:

    s = ë + c1·ė + c2·e,      c1 = 6.5, c2 = 25  →  ωn = 5 rad/s, ζ = 0.65

Continuous-time equivalent control (eq. 19, corrected — docs/design.md §3.1).
From A1·θ‴ + A2·θ″ + A3·θ′ = C·u (eq. 17) and ṡ = θd‴ − θ‴ + c1·ë + c2·ė = 0:

    u_eq = (A1/C)·θd‴ + (A2/C)·θd″ + (A3/C)·θd′ + ((A1·c1 − A2)/C)·ë + ((A1·c2 − A3)/C)·ė

(the paper prints θd″, θd′, θd in place of θd‴, θd″, θd′). The smooth law (eq. 20)
u = u_eq + γ·s then gives ṡ = −(C·γ/A1)·s: with the paper's motor and γ = 0.95 a
reaching rate κ = Cγ/A1 ≈ 3.9·10⁶ s⁻¹. Held over any realistic sampling period T
(κ·T ≫ 2) that loop is violently unstable — :class:`LiteralSmoothSlidingMode`
keeps the literal law so that ``spray-hil analyze`` can show it.

Sampled-data realization used by spray-hil (:class:`SmoothSlidingMode`)
-----------------------------------------------------------------------
Keep the paper's surface and its smooth, sign-free reaching term, but design the
reaching law on the exactly discretized plant. With x = [θ, θ′, θ″], the ZOH
model x(k+1) = Φ·x(k) + Γ·(u(k) + d) (eq. 17 at period T, d the observer's
input disturbance) and S = [c2, c1, 1], s(k) = S·(x_d(k) − x(k)). Requiring the
discrete smooth reaching law

    s(k+1) = λ·s(k),      λ = exp(−κ·T),  0 ≤ λ < 1

and solving for u gives

    u(k) = u_eq(k) + γ_d·s(k) − d̂
    u_eq(k) = [S·x_d(k+1) − S·Φ·x̂(k) − s(k)] / (S·Γ)        (keeps s constant)
    γ_d = (1 − λ) / (S·Γ)                                    (smooth reaching gain)

As T → 0, S·Γ → C·T/A1, u_eq tends to eq. 19 and γ_d → κ·A1/C: the paper's
γ is the continuous limit of γ_d for κ = Cγ/A1. spray-hil realizes a finite κ
(``reaching_rate_per_s``, default 60 s⁻¹, well above the surface's ωn = 5 rad/s
and well below the sampling rate), so the closed loop is stable for every
rate from 250 Hz to 2 kHz by construction: on the nominal model the s-dynamics
have the single eigenvalue λ and the remaining ones are the sampled zeros of
S·(zI − Φ)⁻¹·Γ, which lie within 10⁻⁴ of the sampled sliding dynamics
exp(T·roots(s² + c1·s + c2)).
``spray-hil analyze`` computes the eigenvalues of the whole linearized loop
(plant, observer, one-period delay, law) numerically from this code.

Conventional sliding mode (eq. 12, :class:`ConventionalSlidingMode`) replaces
γ_d·s by β·sgn(s) on the same discrete equivalent control: the paper's baseline,
which chatters at the sampling rate.
"""

from __future__ import annotations

import math

from spray_hil.config import ControllerConfig
from spray_hil.observer import WheelEstimate, WheelModel
from spray_hil.wheel_law import LawOutput, WheelLaw, WheelReference, errors


def sliding_surface(e: float, de: float, dde: float, c1: float, c2: float) -> float:
    """Eq. 14: s = ë + c1·ė + c2·e."""
    return dde + c1 * de + c2 * e


def equivalent_control(
    ref: WheelReference, de: float, dde: float, a1: float, a2: float, a3: float, c: float, c1: float, c2: float
) -> float:
    """Eq. 19 (corrected derivative orders, docs/design.md §3.1), continuous time."""
    return (
        a1 * ref.jerk_rad_s3 + a2 * ref.accel_rad_s2 + a3 * ref.rate_rad_s
        + (a1 * c1 - a2) * dde + (a1 * c2 - a3) * de
    ) / c


class _DiscreteSurfaceLaw(WheelLaw):
    """Shared part of the sampled-data sliding laws: surface and discrete equivalent control."""

    c1: float
    c2: float
    compensate: bool

    def _setup(self, c1: float, c2: float, compensate: bool) -> None:
        self.c1, self.c2, self.compensate = c1, c2, compensate
        phi, gamma = self.model.phi, self.model.gamma
        t = self.model.period_s
        s = (c2, c1, 1.0)
        self._t = t
        self._sphi = tuple(float(sum(s[i] * phi[i][j] for i in range(3))) for j in range(3))
        self._sgamma = float(sum(s[i] * gamma[i] for i in range(3)))

    def discrete_equivalent(self, ref: WheelReference, est: WheelEstimate) -> tuple[float, float]:
        """(u_eq, s): the voltage that keeps s(k+1) = s(k) on the nominal model, and s(k)."""
        sp0, sp1, sp2 = self._sphi
        return discrete_equivalent_of(
            ref.angle_rad, ref.rate_rad_s, ref.accel_rad_s2, ref.jerk_rad_s3,
            est.angle_rad, est.speed_rad_s, est.accel_rad_s2, est.disturbance_v,
            self.c1, self.c2, self._t, sp0, sp1, sp2, self._sgamma, self.compensate,
        )


# The laws' per-cycle arithmetic on plain floats: the classes below and the compiled offline loop
# (spray_hil/offline_kernel.py) call the same code.


def discrete_equivalent_of(
    th: float, w: float, acc: float, j: float, x0: float, x1: float, x2: float, d: float,
    c1: float, c2: float, t: float, sp0: float, sp1: float, sp2: float, sgamma: float, compensate: bool,
) -> tuple[float, float]:
    """(u_eq, s) of :meth:`_DiscreteSurfaceLaw.discrete_equivalent`: reference (θd, θd′, θd″, θd‴), estimate (θ, θ′, θ″, d)."""
    # eq. 14 on e = θd − θ (errors() and sliding_surface(), written out: this runs every period)
    s = (acc - x2) + c1 * (w - x1) + c2 * (th - x0)
    # desired state one period ahead, from the reference's Taylor expansion
    h2 = 0.5 * t * t
    xd0 = th + t * w + h2 * acc + t * t * t * j / 6.0
    xd1 = w + t * acc + h2 * j
    xd2 = acc + t * j
    s_xd1 = c2 * xd0 + c1 * xd1 + xd2
    s_phi_x = sp0 * x0 + sp1 * x1 + sp2 * x2
    u_eq = (s_xd1 - s_phi_x - s) / sgamma
    if compensate:
        u_eq -= d
    return u_eq, s


def ssmc_voltage(u_eq: float, s: float, gamma_d: float) -> float:
    """Eq. 13 as the discrete reaching law s(k+1) = λ·s(k)."""
    return u_eq + gamma_d * s


def smc_voltage(u_eq: float, s: float, beta_v: float) -> float:
    """Eq. 12: u_eq + β·sgn(s), sgn(0) = 0."""
    return u_eq + beta_v * math.copysign(1.0, s) if s != 0.0 else u_eq


class SmoothSlidingMode(_DiscreteSurfaceLaw):
    """Smooth sliding mode control (eq. 13), realized as the discrete reaching law s(k+1) = λ·s(k)."""

    kind = "ssmc"

    def __init__(self, model: WheelModel, cfg: ControllerConfig) -> None:
        super().__init__(model, cfg)
        p = cfg.ssmc
        self._setup(p.c1, p.c2, p.compensate_disturbance)
        self.lam = math.exp(-p.reaching_rate_per_s * model.period_s)
        self.gamma_d = (1.0 - self.lam) / self._sgamma

    def voltage(self, ref: WheelReference, est: WheelEstimate) -> LawOutput:
        u_eq, s = self.discrete_equivalent(ref, est)
        return LawOutput(ssmc_voltage(u_eq, s, self.gamma_d), s)


class ConventionalSlidingMode(_DiscreteSurfaceLaw):
    """Conventional sliding mode control (eq. 12): u = u_eq + β·sgn(s)."""

    kind = "smc"

    def __init__(self, model: WheelModel, cfg: ControllerConfig) -> None:
        super().__init__(model, cfg)
        self._setup(cfg.smc.c1, cfg.smc.c2, cfg.smc.compensate_disturbance)
        self.beta = cfg.smc.beta_v

    def voltage(self, ref: WheelReference, est: WheelEstimate) -> LawOutput:
        u_eq, s = self.discrete_equivalent(ref, est)
        return LawOutput(smc_voltage(u_eq, s, self.beta), s)


class LiteralSmoothSlidingMode(WheelLaw):
    """The paper's eq. 20 (with eq. 19 corrected) evaluated at the sampling instants, as printed.

    Kept to demonstrate docs/design.md §3.2: it is unstable at every realistic rate.
    """

    kind = "ssmc-literal"

    def __init__(self, model: WheelModel, cfg: ControllerConfig) -> None:
        super().__init__(model, cfg)
        self.p = cfg.ssmc

    def voltage(self, ref: WheelReference, est: WheelEstimate) -> LawOutput:
        k = self.model.coeffs
        e, de, dde = errors(ref, est)
        s = sliding_surface(e, de, dde, self.p.c1, self.p.c2)
        u = equivalent_control(ref, de, dde, k.a1, k.a2, k.a3, k.c, self.p.c1, self.p.c2) + self.p.gamma * s
        return LawOutput(u, s)
