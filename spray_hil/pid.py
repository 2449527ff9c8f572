"""PID baseline: the industry-standard drive loop on the motor-angle error.

Law (parallel form, one per wheel, evaluated once per control period T)::

    e  = θd − θ̂                         motor-angle error (the guidance's "angle to go")
    ė  = θd′ − θ̂′                       estimated error rate (observer speed, see below)
    ėf = ėf + α·(ė − ėf),  α = 1 − exp(−2π·f_D·T)     first-order derivative filter
    u  = kp·e + I + kd·ėf  [+ u_ff]
    I  = I + ki·e·T                      (forward Euler; frozen by anti-windup, below)

Derivative. The derivative acts on the *estimated error rate*: θ̂′ is the speed
estimate of the controller's observer (:mod:`spray_hil.observer`), exactly what an
industrial servo drive differentiates — its velocity estimate, not a second
difference of encoder counts. ``derivative_filter_hz`` (default 100 Hz, 628 rad/s,
far above the 5 rad/s loop) adds the usual first-order D-filter on top, so the
law behaves like a textbook filtered-derivative PID; its state is part of
:meth:`PidController.get_state`. θd′ is analytic (reference twist), so
derivative-on-error causes no derivative kick.

Anti-windup: conditional integration (clamping). The integrator advances in
:meth:`~PidController.voltage`; :meth:`~PidController.applied` receives the voltage
actually sent after saturation and takes the step back when the output was
saturated and that step pushed it further into saturation. Without saturation
(or if ``applied`` is never called) it is a plain integrator. Parameter-free, so
no anti-windup gain has to be tuned in favour of or against the baseline.

Feed-forward (OFF by default; ``pid.feedforward`` if the config has that field).
The baseline is *plain* PID: a drive tuned by its gains alone, without a model
of the plant. With it on, the law adds the nominal model's inverse
u_ff = (A3·θd′ + A2·θd″ + A1·θd‴)/C, which makes the nominal tracking error
independent of the reference — the same information the sliding mode's
equivalent control uses. The tuning tool can evaluate both.

Tuning rule 1 — bandwidth matching (:func:`pid_gains_for_bandwidth`). On the
reduced model θ/u ≈ K/(s·(τs + 1)), K = C/A3, τ = A2/A3 (the electrical pole,
A2/A1 ≈ 6236 s⁻¹, is ~140× faster than the mechanical one and is dropped), the
PID closed loop has the characteristic polynomial

    τ·s³ + (1 + K·kd)·s² + K·kp·s + K·ki

Placing its roots at (s² + 2ζωn·s + ωn²)(s + p3), p3 = p3_factor·ωn, gives

    kd = (τ·(2ζωn + p3) − 1)/K,   kp = τ·(ωn² + 2ζωn·p3)/K,   ki = τ·ωn²·p3/K

:func:`matched_pid_gains` takes ωn = √c2, ζ = c1/(2√c2) from the SSMC surface and
p3 = κ (the SSMC's discrete reaching rate): on the nominal model the SSMC's error
dynamics are exactly (s² + c1·s + c2)(s + κ), so this PID has the *same* closed-loop
poles. kd ≥ 0 requires p3 ≥ 1/τ − 2ζωn (the plant's own mechanical pole cannot
be slowed without negative derivative gain); below that a ConfigError says so.
Tuning rule 2 is the optimizer in ``tools/tune_baselines.py`` (docs/tuning.md).
"""

from __future__ import annotations

import math
from abc import abstractmethod

from spray_hil.config import ControllerConfig, SsmcConfig
from spray_hil.errors import ConfigError
from spray_hil.observer import WheelEstimate, WheelModel
from spray_hil.wheel_law import LawOutput, WheelLaw, WheelReference


def reduced_model(model: WheelModel) -> tuple[float, float]:
    """(K, τ) of θ/u ≈ K/(s(τs+1)): K = C/A3 [rad/s/V], τ = A2/A3 [s]."""
    k = model.coeffs
    return k.c / k.a3, k.a2 / k.a3


def _check_positive(where: str, **values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
            raise ConfigError(f"{where}: {name} must be a finite number > 0, got {v!r}")


def pid_gains_for_bandwidth(model: WheelModel, omega_n: float, zeta: float, p3_factor: float) -> tuple[float, float, float]:
    """(kp [V/rad], ki [V/(rad·s)], kd [V·s/rad]) placing the reduced loop's poles (see module doc)."""
    _check_positive("pid_gains_for_bandwidth", omega_n=omega_n, zeta=zeta, p3_factor=p3_factor)
    gain, tau = reduced_model(model)
    p3 = p3_factor * omega_n
    kd = (tau * (2.0 * zeta * omega_n + p3) - 1.0) / gain
    if kd < 0.0:
        minimum = (1.0 / tau - 2.0 * zeta * omega_n) / omega_n
        raise ConfigError(
            f"pid_gains_for_bandwidth: p3_factor={p3_factor} puts the third pole at {p3:.3g} rad/s, slower than the "
            f"plant's mechanical pole allows without negative kd; use p3_factor >= {minimum:.4g}"
        )
    kp = tau * (omega_n * omega_n + 2.0 * zeta * omega_n * p3) / gain
    ki = tau * omega_n * omega_n * p3 / gain
    return kp, ki, kd


def surface_bandwidth(ssmc: SsmcConfig) -> tuple[float, float]:
    """(ωn, ζ) of the sliding surface s² + c1·s + c2."""
    omega_n = math.sqrt(ssmc.c2)
    return omega_n, ssmc.c1 / (2.0 * omega_n)


def matched_pid_gains(model: WheelModel, cfg: ControllerConfig) -> tuple[float, float, float]:
    """Gains giving the PID the SSMC's nominal closed-loop poles: surface (ωn, ζ) and p3 = κ."""
    omega_n, zeta = surface_bandwidth(cfg.ssmc)
    return pid_gains_for_bandwidth(model, omega_n, zeta, cfg.ssmc.reaching_rate_per_s / omega_n)


def model_feedforward(model: WheelModel, ref: WheelReference) -> float:
    """Inverse of the nominal model along the reference: (A3·θd′ + A2·θd″ + A1·θd‴)/C [V]."""
    k = model.coeffs
    return feedforward_of(ref.rate_rad_s, ref.accel_rad_s2, ref.jerk_rad_s3, k.a1, k.a2, k.a3, k.c)


# The baselines' per-cycle arithmetic on plain floats: the classes below, spray_hil/fuzzy.py and the
# compiled offline loop (spray_hil/offline_kernel.py) call the same code.


def feedforward_of(rate: float, accel: float, jerk: float, a1: float, a2: float, a3: float, c: float) -> float:
    """(A3·θd′ + A2·θd″ + A1·θd‴)/C on plain floats."""
    return (a3 * rate + a2 * accel + a1 * jerk) / c


def integrator_advance(value: float, gain: float, error: float, period_s: float) -> tuple[float, float]:
    """(new value, step) of one forward-Euler period of ∫ gain·e dt."""
    step = gain * error * period_s
    return value + step, step


def integrator_after_saturation(value: float, before: float, step: float, raw_v: float, sent_v: float) -> float:
    """The integrator once the sent voltage is known: the last step taken back if the output was
    clipped and that step pushed it further out (conditional integration)."""
    excess = raw_v - sent_v
    if excess != 0.0 and step * excess > 0.0:
        return before
    return value


def integral_law_voltage(
    feedback_v: float, integrator_v: float, feedforward: bool, rate: float, accel: float, jerk: float,
    a1: float, a2: float, a3: float, c: float,
) -> float:
    """u = feedback + I [+ u_ff] of :class:`IntegralFeedbackLaw` (the integrator before this period's step)."""
    u = feedback_v + integrator_v
    if feedforward:
        u += feedforward_of(rate, accel, jerk, a1, a2, a3, c)
    return u


def pid_feedback_of(e: float, de: float, rate_f: float, alpha: float, kp: float, kd: float) -> tuple[float, float]:
    """(kp·e + kd·ėf, ėf): the filtered-derivative PD part with the filter advanced one period."""
    rate_f = rate_f + alpha * (de - rate_f)
    return kp * e + kd * rate_f, rate_f


class ConditionalIntegrator:
    """∫ gain·e dt with conditional-integration anti-windup (shared by the PID and fuzzy laws)."""

    __slots__ = ("gain", "period_s", "value", "_step", "_before")

    def __init__(self, gain: float, period_s: float) -> None:
        self.gain = gain
        self.period_s = period_s
        self.value = 0.0
        self._step = 0.0
        self._before = 0.0

    def advance(self, error: float) -> None:
        """Integrate one period (optimistically; :meth:`saturated` may take it back)."""
        self._before = self.value
        self.value, self._step = integrator_advance(self.value, self.gain, error, self.period_s)

    def saturated(self, raw_v: float, sent_v: float) -> None:
        """Take the last step back if the output was clipped and the step pushed it further out."""
        self.value = integrator_after_saturation(self.value, self._before, self._step, raw_v, sent_v)
        self._step = 0.0

    def reset(self) -> None:
        self.value = self._before = self._step = 0.0


class IntegralFeedbackLaw(WheelLaw):
    """Shared skeleton of the baselines: u = feedback(e, ė) + I [+ u_ff], I with conditional integration.

    State vector: (I, *feedback state). Subclasses implement :meth:`_feedback` and,
    if their feedback has state, :meth:`_feedback_state` / :meth:`_set_feedback_state`.
    """

    state_names: tuple[str, ...] = ("integrator_v",)

    def _setup(self, ki: float, feedforward: bool) -> None:
        self.feedforward = feedforward
        self._integrator = ConditionalIntegrator(ki, self.model.period_s)
        self._raw_v = 0.0

    @abstractmethod
    def _feedback(self, e: float, de: float) -> float:
        """Voltage of the (stateful) feedback part; called once per period."""

    def _feedback_state(self) -> tuple[float, ...]:
        return ()

    def _set_feedback_state(self, state: tuple[float, ...]) -> None:  # noqa: B027 - stateless by default
        pass

    def voltage(self, ref: WheelReference, est: WheelEstimate) -> LawOutput:
        e = ref.angle_rad - est.angle_rad
        k = self.model.coeffs
        u = integral_law_voltage(
            self._feedback(e, ref.rate_rad_s - est.speed_rad_s), self._integrator.value, self.feedforward,
            ref.rate_rad_s, ref.accel_rad_s2, ref.jerk_rad_s3, k.a1, k.a2, k.a3, k.c,
        )
        self._integrator.advance(e)
        self._raw_v = u
        return LawOutput(u, 0.0)

    def applied(self, voltage_v: float) -> None:
        self._integrator.saturated(self._raw_v, voltage_v)

    def reset(self) -> None:
        self._integrator.reset()
        self._raw_v = 0.0
        self._set_feedback_state(tuple(0.0 for _ in self._feedback_state()))

    def get_state(self) -> tuple[float, ...]:
        """(integrator [V], *feedback state)."""
        return (self._integrator.value, *self._feedback_state())

    def set_state(self, state: tuple[float, ...]) -> None:
        n = 1 + len(self._feedback_state())
        if len(state) != n:
            raise ValueError(f"{type(self).__name__}.set_state: expected {n} values {self.state_names}, got {len(state)}")
        self._integrator.value = float(state[0])
        self._set_feedback_state(tuple(float(v) for v in state[1:]))


class PidController(IntegralFeedbackLaw):
    """Parallel PID on the motor-angle error, filtered derivative on the observer's error rate."""

    kind = "pid"
    state_names = ("integrator_v", "filtered_rate_rad_s")

    def __init__(self, model: WheelModel, cfg: ControllerConfig) -> None:
        super().__init__(model, cfg)
        p = cfg.pid
        self.kp = p.kp_v_per_rad
        self.ki = p.ki_v_per_rad_s
        self.kd = p.kd_v_s_per_rad
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * p.derivative_filter_hz * model.period_s)
        self._rate_f = 0.0
        # pid.feedforward is read with its documented default until config.py carries the field
        self._setup(self.ki, bool(getattr(p, "feedforward", False)))

    def _feedback(self, e: float, de: float) -> float:
        u, self._rate_f = pid_feedback_of(e, de, self._rate_f, self._alpha, self.kp, self.kd)
        return u

    def _feedback_state(self) -> tuple[float, ...]:
        return (self._rate_f,)

    def _set_feedback_state(self, state: tuple[float, ...]) -> None:
        (self._rate_f,) = state
