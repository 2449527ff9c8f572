"""The robot's tracking controller: one object, run unchanged offline, in HIL and on the robot.

Per control cycle k (time t_k, period T) it takes only what a real controller
has — the two encoder counts sampled at the SYNC of t_k and the reference — and
returns the two voltages to send. Timing follows synchronous CAN drives: a
command sent in cycle k becomes active at the SYNC of t_{k+1}, so

    voltage over [t_k, t_{k+1})   = output of cycle k−1   (already on its way)
    output of cycle k             acts over [t_{k+1}, t_{k+2})

The controller therefore predicts every wheel's state to t_{k+1} with its
observer (using the voltage already committed for [t_k, t_{k+1})) and evaluates
guidance and the per-wheel law there: the one-period transport delay is
compensated exactly on the nominal model, for every law alike.

Pipeline: encoder counts → odometry (eq. 10, :mod:`spray_hil.kinematics`) and
observers (:mod:`spray_hil.observer`) → prediction to t_{k+1} → guidance by the
paper's inverse kinematics (:mod:`spray_hil.guidance`) → per-wheel law
(:mod:`spray_hil.sliding_mode`, :mod:`spray_hil.fuzzy`, :mod:`spray_hil.pid`) →
saturation that scales both wheels together to keep the commanded curvature.
"""

from __future__ import annotations

import copy
import importlib
import math
from dataclasses import dataclass
from enum import IntEnum

from spray_hil.config import Config, ControllerKind
from spray_hil.errors import ConfigError
from spray_hil.guidance import Guidance, feedforward_of, navigation_of
from spray_hil.kinematics import Pose, odometry_increment, odometry_step
from spray_hil.motor import command_limit, drive_coefficients, effective_inertia
from spray_hil.observer import WheelEstimate, WheelModel, WheelObserver, interval_index, make_wheel_model
from spray_hil.trajectories import ReferenceSample, Trajectory
from spray_hil.wheel_law import WheelLaw, WheelReference

# name → "module:Class"; imported on demand so a law's module is only loaded when used
LAWS: dict[str, str] = {
    "ssmc": "spray_hil.sliding_mode:SmoothSlidingMode",
    "smc": "spray_hil.sliding_mode:ConventionalSlidingMode",
    "ssmc-literal": "spray_hil.sliding_mode:LiteralSmoothSlidingMode",
    "fuzzy": "spray_hil.fuzzy:FuzzyController",
    "pid": "spray_hil.pid:PidController",
}


def law_class(kind: str) -> type[WheelLaw]:
    try:
        module, name = LAWS[kind].split(":")
    except KeyError as exc:
        raise ConfigError(f"controller.kind: unknown controller {kind!r}; known: {', '.join(sorted(LAWS))}") from exc
    cls: type[WheelLaw] = getattr(importlib.import_module(module), name)
    return cls


def nominal_wheel_model(cfg: Config, period_s: float | None = None) -> WheelModel:
    """The controller's model of one drive: paper motor constants, reflected robot inertia.

    For ``drive.command: voltage`` eq. 17 from terminal voltage; for ``current`` the mechanics
    behind the drive's current loop from the current target (:func:`spray_hil.motor.drive_coefficients`).
    The model's command limit is then in the drive's units (V or A), and so is every law's output.
    """
    t = cfg.controller.period_ns * 1e-9 if period_s is None else period_s
    k = drive_coefficients(cfg, inertia_kg_m2=effective_inertia(cfg))
    return make_wheel_model(k, t, cfg.drive.encoder_counts_per_rev, command_limit(cfg))


class DriveOutput(IntEnum):
    """What a drive did with its output at a SYNC, as its feedback tells (``cmd_fresh``, state).

    The controller's observer is driven by the voltage each drive actually applies: a command
    that arrived late or not at all must not enter the model as if it had been applied (it would
    be estimated as a disturbance and "compensated").
    """

    LATCHED = 0  # the command sent for this SYNC was taken: it applies until the next SYNC
    HELD = 1  # no new command arrived: the drive keeps its previous output
    OFF = 2  # not enabled: 0 V


# WheelInternals and ControlOutput are built every control cycle: their __init__ sets the slots
# directly, the generated frozen __init__ goes through object.__setattr__ per field at twice the cost


@dataclass(frozen=True, slots=True, init=False)
class WheelInternals:
    estimate: WheelEstimate  # at t_k
    desired_angle_rad: float  # at t_{k+1}
    error_rad: float
    error_rate_rad_s: float
    error_accel_rad_s2: float
    sliding_s: float
    voltage_v: float  # sent, after saturation
    unsaturated_v: float

    def __init__(
        self, estimate: WheelEstimate, desired_angle_rad: float, error_rad: float, error_rate_rad_s: float,
        error_accel_rad_s2: float, sliding_s: float, voltage_v: float, unsaturated_v: float,
    ) -> None:
        s0, s1, s2, s3, s4, s5, s6, s7 = _set_wheel
        s0(self, estimate)
        s1(self, desired_angle_rad)
        s2(self, error_rad)
        s3(self, error_rate_rad_s)
        s4(self, error_accel_rad_s2)
        s5(self, sliding_s)
        s6(self, voltage_v)
        s7(self, unsaturated_v)


@dataclass(frozen=True, slots=True, init=False)
class ControlOutput:
    voltage_v: tuple[float, float]
    pose: Pose  # odometry estimate at t_k
    pose_error: tuple[float, float, float]  # (x_e, y_e, θ_e) at t_{k+1}, robot frame
    reference: ReferenceSample  # at t_{k+1}
    left: WheelInternals
    right: WheelInternals
    saturated: bool
    fault: str = ""

    def __init__(
        self, voltage_v: tuple[float, float], pose: Pose, pose_error: tuple[float, float, float],
        reference: ReferenceSample, left: WheelInternals, right: WheelInternals, saturated: bool, fault: str = "",
    ) -> None:
        s0, s1, s2, s3, s4, s5, s6, s7 = _set_output
        s0(self, voltage_v)
        s1(self, pose)
        s2(self, pose_error)
        s3(self, reference)
        s4(self, left)
        s5(self, right)
        s6(self, saturated)
        s7(self, fault)


_set_wheel = tuple(WheelInternals.__dict__[name].__set__ for name in WheelInternals.__slots__)
_set_output = tuple(ControlOutput.__dict__[name].__set__ for name in ControlOutput.__slots__)


def saturate_pair(u_left: float, u_right: float, limit_v: float) -> tuple[float, float, bool]:
    """Scale both voltages by one factor so the larger fits the limit (keeps their ratio)."""
    peak = max(abs(u_left), abs(u_right))
    if peak <= limit_v:
        return u_left, u_right, False
    k = limit_v / peak
    return u_left * k, u_right * k, True


# The per-cycle glue on plain floats: TrackingController.step and the compiled offline loop
# (spray_hil/offline_kernel.py) call the same functions around the same observer and law code.


def odometry_from_counts(
    x_m: float, y_m: float, theta_rad: float, counts_l: int, counts_r: int, last_l: int, last_r: int,
    motor_rad_per_count: float, wheel_per_motor: float, wheel_radius_m: float, half_track_m: float,
) -> tuple[float, float, float]:
    """Eq. 10 odometry over the encoder increments since the last cycle: the new (x, y, θ)."""
    return odometry_increment(
        x_m, y_m, theta_rad, (counts_l - last_l) * motor_rad_per_count * wheel_per_motor,
        (counts_r - last_r) * motor_rad_per_count * wheel_per_motor, wheel_radius_m, half_track_m,
    )


def wheel_references(
    x_m: float, y_m: float, theta_rad: float, est_l_rad: float, est_r_rad: float, pred_l_rad: float, pred_r_rad: float,
    ref_x_m: float, ref_y_m: float, ref_theta_rad: float, v: float, w: float, dv: float, dw: float, ddv: float, ddw: float,
    wheel_per_motor: float, wheel_radius_m: float, half_track_m: float,
    motor_rad_per_m: float, guidance_half_track_m: float, lookahead_m: float, max_navigation_rad: float,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float]:
    """Guidance at t_{k+1}: (θd, θd′, θd″, θd‴) left, the same right, and the pose error (x_e, y_e, θ_e).

    The pose is predicted to t_{k+1} by the observers' predicted motor increments.
    """
    px, py, pth = odometry_increment(
        x_m, y_m, theta_rad, (pred_l_rad - est_l_rad) * wheel_per_motor, (pred_r_rad - est_r_rad) * wheel_per_motor,
        wheel_radius_m, half_track_m,
    )
    e_left, e_right, xe, ye, the = navigation_of(
        ref_x_m, ref_y_m, ref_theta_rad, px, py, pth, motor_rad_per_m, guidance_half_track_m, lookahead_m, max_navigation_rad
    )
    rate_l, accel_l, jerk_l, rate_r, accel_r, jerk_r = feedforward_of(
        v, w, dv, dw, ddv, ddw, motor_rad_per_m, guidance_half_track_m
    )
    return pred_l_rad + e_left, rate_l, accel_l, jerk_l, pred_r_rad + e_right, rate_r, accel_r, jerk_r, xe, ye, the


def limit_pair(raw_l: float, raw_r: float, limit_v: float) -> tuple[float, float, bool, bool]:
    """(u_left, u_right, saturated, non-finite): a non-finite output becomes 0 V, then :func:`saturate_pair`."""
    nonfinite = False
    if not math.isfinite(raw_l):
        raw_l, nonfinite = 0.0, True
    if not math.isfinite(raw_r):
        raw_r, nonfinite = 0.0, True
    ul, ur, saturated = saturate_pair(raw_l, raw_r, limit_v)
    return ul, ur, saturated, nonfinite


class TrackingController:
    """Reference → voltages. ``reset`` once with the first counts, then ``step`` every period."""

    def __init__(self, cfg: Config, trajectory: Trajectory, initial_pose: Pose) -> None:
        self.cfg = cfg
        self.kind: ControllerKind = cfg.controller.kind
        self.period_ns = cfg.controller.period_ns
        self._t = self.period_ns * 1e-9
        self.model = nominal_wheel_model(cfg)
        cls = law_class(self.kind)
        self.laws = (cls(self.model, cfg.controller), cls(self.model, cfg.controller))
        # one Riccati solution for both wheels (same model, same tuning); the copy has its own state
        observer = WheelObserver(self.model, cfg.controller.observer)
        self.observers = (observer, copy.copy(observer))
        self.guidance = Guidance(cfg)
        self.trajectory = trajectory
        self._initial_pose = initial_pose
        self._motor_rad_per_count = 2.0 * math.pi / cfg.drive.encoder_counts_per_rev
        self._wheel_per_motor = 1.0 / cfg.drive.gear_ratio
        self._r, self._b = cfg.robot.wheel_radius_m, cfg.robot.half_track_m
        self._limit = self.model.voltage_limit_v
        self._guidance_par = self.guidance.parameters
        self._started = False
        self.reset((0, 0))

    def reset(self, counts: tuple[int, int], pose: Pose | None = None) -> None:
        """Start (or restart) from these counts at a known pose; all voltages zero."""
        self.pose = self._initial_pose if pose is None else pose
        self._counts = counts
        for obs, c in zip(self.observers, counts):
            obs.reset(c)
        for law in self.laws:
            law.reset()
        self._u_last = (0.0, 0.0)  # over [t_{k-1}, t_k)
        self._u_active = (0.0, 0.0)  # over [t_k, t_{k+1})
        self._late_ns: float = 0.0  # the last sample's time after its t_k (the observers' state is at that offset)
        self._started = False

    def hold_zero(self) -> None:
        """Safe state: the committed voltages are zero from now on (the drives were told so)."""
        self._u_last = self._u_active = (0.0, 0.0)

    def step(self, t_ns: int, counts: tuple[int, int] | None,
             drive_output: tuple[DriveOutput, DriveOutput] | None = None, late_ns: float = 0,
             next_late_ns: float = 0) -> ControlOutput:
        """One cycle; ``counts=None`` when the feedback of this cycle was lost (coast on the model).

        ``drive_output``: what each drive did at this cycle's SYNC (None: as commanded, which is
        what the offline simulator's drives always do). The voltage over the coming period is
        then the one the drive applies, not the one the controller sent.

        ``late_ns``: how long after t_k this cycle's SYNC left, its sample's time (real time; 0 on
        the grid); ``next_late_ns``: how long after t_{k+1} the next SYNC, which carries this
        command, is expected to leave. The observers propagate over the interval since the last
        sample and predict over the one to the next SYNC (:func:`~spray_hil.observer.interval_index`).
        """
        if drive_output is not None:
            self._u_active = (
                _applied(drive_output[0], self._u_active[0], self._u_last[0]),
                _applied(drive_output[1], self._u_active[1], self._u_last[1]),
            )
        k_wheel = self._wheel_per_motor
        if counts is None:
            if not self._started:
                raise ValueError("the first cycle needs encoder counts")
            before = (self.observers[0].estimate().angle_rad, self.observers[1].estimate().angle_rad)
            est = (self.observers[0].coast(self._u_last[0]), self.observers[1].coast(self._u_last[1]))
            # advance a fractional "virtual count" so the next real count is not double-counted
            per_count = self._motor_rad_per_count
            counts = (
                self._counts[0] + (est[0].angle_rad - before[0]) / per_count,  # type: ignore[assignment]
                self._counts[1] + (est[1].angle_rad - before[1]) / per_count,
            )
            dl = (counts[0] - self._counts[0]) * per_count * k_wheel
            dr = (counts[1] - self._counts[1]) * per_count * k_wheel
            self.pose = odometry_step(self.pose, dl, dr, self._r, self._b)
        elif self._started:
            # written out per wheel with locals from here on: this runs every control period
            u_l, u_r = self._u_last
            c_l, c_r = counts
            since = interval_index(late_ns - self._late_ns, self.period_ns)
            est = (self.observers[0].update(c_l, u_l, since), self.observers[1].update(c_r, u_r, since))
            self._late_ns = late_ns
            last_l, last_r = self._counts
            p = self.pose
            self.pose = Pose(*odometry_from_counts(
                p.x_m, p.y_m, p.theta_rad, c_l, c_r, last_l, last_r, self._motor_rad_per_count, k_wheel, self._r, self._b
            ))
        else:
            for obs, c in zip(self.observers, counts):
                obs.reset(c)
            est = (self.observers[0].estimate(), self.observers[1].estimate())
            self._late_ns = late_ns
            self._started = True
        self._counts = counts
        est_l, est_r = est
        a_l, a_r = self._u_active
        ahead = interval_index(next_late_ns - self._late_ns, self.period_ns)
        pred_l, pred_r = self.observers[0].predict(a_l, ahead), self.observers[1].predict(a_r, ahead)
        ref = self.trajectory.sample(t_ns * 1e-9 + self._t)
        p = self.pose
        gk, gb, look, max_nav = self._guidance_par
        th_l, rate_l, accel_l, jerk_l, th_r, rate_r, accel_r, jerk_r, xe, ye, the = wheel_references(
            p.x_m, p.y_m, p.theta_rad, est_l.angle_rad, est_r.angle_rad, pred_l.angle_rad, pred_r.angle_rad,
            ref.x_m, ref.y_m, ref.theta_rad, ref.v_m_s, ref.omega_rad_s, ref.dv_m_s2, ref.domega_rad_s2, ref.ddv_m_s3,
            ref.ddomega_rad_s3, k_wheel, self._r, self._b, gk, gb, look, max_nav,
        )
        ref_l = WheelReference(th_l, rate_l, accel_l, jerk_l)
        ref_r = WheelReference(th_r, rate_r, accel_r, jerk_r)
        law_l, law_r = self.laws
        out_l, out_r = law_l.voltage(ref_l, pred_l), law_r.voltage(ref_r, pred_r)
        raw_l, raw_r = out_l.voltage_v, out_r.voltage_v
        ul, ur, saturated, nonfinite = limit_pair(raw_l, raw_r, self._limit)
        fault = "non-finite control output" if nonfinite else ""
        if nonfinite:
            raw_l = raw_l if math.isfinite(raw_l) else 0.0
            raw_r = raw_r if math.isfinite(raw_r) else 0.0
        law_l.applied(ul)
        law_r.applied(ur)
        self._u_last, self._u_active = self._u_active, (ul, ur)
        left = WheelInternals(
            est_l, ref_l.angle_rad, ref_l.angle_rad - pred_l.angle_rad, rate_l - pred_l.speed_rad_s,
            accel_l - pred_l.accel_rad_s2, out_l.sliding_s, ul, raw_l,
        )
        right = WheelInternals(
            est_r, ref_r.angle_rad, ref_r.angle_rad - pred_r.angle_rad, rate_r - pred_r.speed_rad_s,
            accel_r - pred_r.accel_rad_s2, out_r.sliding_s, ur, raw_r,
        )
        return ControlOutput((ul, ur), self.pose, (xe, ye, the), ref, left, right, saturated, fault)


def _applied(output: DriveOutput, sent_v: float, previous_v: float) -> float:
    """The voltage a drive applies from a SYNC on: the command it latched, its previous output, or 0."""
    if output is DriveOutput.LATCHED:
        return sent_v
    if output is DriveOutput.HELD:
        return previous_v
    return 0.0
