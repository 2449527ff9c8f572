"""The tracking controller's cycle as one compiled call: the HIL loop's controller step in numba.

:class:`~spray_hil.controller.TrackingController` spends most of its step in the interpreter
(method calls, value objects). :func:`controller_cycle` is the same cycle on float arrays: it
composes the plain-float functions the Python controller calls (``observer_update``/``propagate``,
``odometry_from_counts``, the trajectory's ``*_sample``, ``wheel_references``,
``discrete_equivalent_of`` with ``ssmc_voltage``/``smc_voltage``, the baselines' integral law,
PID and fuzzy feedback, ``limit_pair``) in the same order, so it gives the same bits. The
offline kernel (:func:`spray_hil.offline_kernel.run_cycles`) calls it for its controller
cycles; :class:`CompiledController` calls it once per HIL period (:func:`make_controller`
picks it when numba is installed and :func:`supports` covers the configuration).

State ``cs`` and constants ``cp`` are float64 arrays (or lists, run as plain Python) with the
layout below; ``out`` receives what :class:`~spray_hil.controller.ControlOutput` carries.
"""

from __future__ import annotations

import functools
import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np

from spray_hil.config import Config, ControllerKind
from spray_hil.controller import (
    ControlOutput, DriveOutput, TrackingController, WheelInternals, limit_pair, odometry_from_counts, saturate_pair,
    wheel_references,
)
from spray_hil.fuzzy import FuzzyController, fuzzy_feedback_of, lookup
from spray_hil.guidance import feedforward_of, navigation_of
from spray_hil.kinematics import Pose, arc_wheel_displacements, odometry_increment, tracking_error_of, wrap_angle
from spray_hil.observer import (
    GAIN_HORIZON, N_INTERVALS, WheelEstimate, interval_index, observer_propagate, observer_update,
)
from spray_hil.pid import (
    IntegralFeedbackLaw, PidController, feedforward_of as model_feedforward_of, integral_law_voltage, integrator_advance,
    integrator_after_saturation, pid_feedback_of,
)
from spray_hil.plant_kernel import _fingerprint, jit_available
from spray_hil.sliding_mode import ConventionalSlidingMode, SmoothSlidingMode, discrete_equivalent_of, smc_voltage, ssmc_voltage
from spray_hil.trajectories import (
    Circle, ComparisonCurve, GreenhouseRows, ReferenceSample, StraightLine, Trajectory, _smoothstep5, circle_sample,
    curve_sample, planar_sample, pose_along, rows_sample, square, straight_sample,
)

LAW_SSMC, LAW_SMC, LAW_PID, LAW_FUZZY = 0, 1, 2, 3
TRAJ_STRAIGHT, TRAJ_CIRCLE, TRAJ_CURVE, TRAJ_ROWS = 0, 1, 2, 3
# DriveOutput as the kernel takes it (the enum's values)
OUT_LATCHED, OUT_HELD, OUT_OFF = int(DriveOutput.LATCHED), int(DriveOutput.HELD), int(DriveOutput.OFF)

# controller state (floats; counts are exact integers below 2**53, fractional after a coasted cycle)
_Z_L, _Z_R = 0, 4  # observer states [θ, θ′, θ″, d]
_CNT_L, _CNT_R, _POSE_X, _POSE_Y, _POSE_TH, _ULAST_L, _ULAST_R, _UACT_L, _UACT_R, _STARTED = range(8, 18)
# the baselines per wheel: integrator, its value before the last step, that step, PID derivative filter
_I_L, _BEFORE_L, _STEP_L, _RATE_F_L, _I_R, _BEFORE_R, _STEP_R, _RATE_F_R = range(18, 26)
_NONFINITE = 26  # cycles whose law output was not finite (sent as 0 V)
_GAP = 27  # periods coasted since the last measurement (both wheels: they coast together)
_LATE = 28  # the last sample's time after its t_k (TrackingController's _late_ns)
N_STATE = 29
# controller constants: observer [F | G] rows (15), scalars, the Kalman gains by gap (4 each,
# GAIN_HORIZON rows), then [F | G] by sample interval (15 each, N_INTERVALS rows); the plant's (_RESOLUTION … _SUBSTEPS) are the offline kernel's, unused here
_FG = 0
(
    _RAD_PER_COUNT, _MOTOR_RAD_PER_COUNT, _WHEEL_PER_MOTOR, _R, _B, _T, _PERIOD_NS, _GK, _GB, _LOOK, _MAX_NAV, _LIMIT,
    _LAW, _C1, _C2, _LAW_T, _SP0, _SP1, _SP2, _SGAMMA, _COMPENSATE, _LAW_GAIN, _TRAJ, _TP0, _TP1, _TP2,
    _RESOLUTION, _SUPPLY, _COUNTS_PER_RAD, _SUBSTEPS,
    # baselines: PID (kp, kd, α) or fuzzy (1/E, 1/DE, U), then the integral gain, its period,
    # feed-forward on/off and the nominal model's A1, A2, A3, C
    _Q0, _Q1, _Q2, _KI, _KI_T, _FF, _A1, _A2, _A3, _AC,
) = range(15, 55)
_GAINS = 55
_INTERVALS = _GAINS + 4 * GAIN_HORIZON
N_PAR = _INTERVALS + 15 * N_INTERVALS

# out: what ControlOutput carries. Voltages sent, pose at t_k, pose error and the reference at
# t_{k+1} (ReferenceSample's fields in order), saturated and non-finite (1.0/0.0), then per wheel
# (left at _WHEEL_L, right at _WHEEL_R) the estimate at t_k, then WheelInternals' floats in order
_U, _POSE, _POSE_ERR, _REF, _SATURATED, _NONFINITE_OUT = 0, 2, 5, 8, 18, 19
_WHEEL_L, _WHEEL_R = 20, 31
(_EST, _DESIRED, _ERR, _ERR_RATE, _ERR_ACCEL, _SLIDING, _SENT, _RAW) = (0, 4, 5, 6, 7, 8, 9, 10)
N_OUT = 42
#: the flat output's layout (:meth:`CompiledController.step_flat`, :func:`flat_output`), for its readers
FLAT_U, FLAT_POSE, FLAT_POSE_ERR, FLAT_REF, FLAT_SATURATED, FLAT_NONFINITE = _U, _POSE, _POSE_ERR, _REF, _SATURATED, _NONFINITE_OUT
FLAT_WHEEL_L, FLAT_WHEEL_R = _WHEEL_L, _WHEEL_R
#: within a wheel's block: the estimate's angle, speed, accel, disturbance, then WheelInternals' floats
(FLAT_ANGLE, FLAT_SPEED, FLAT_DESIRED, FLAT_ERR, FLAT_ERR_RATE, FLAT_ERR_ACCEL, FLAT_SLIDING, FLAT_SENT) = (
    _EST, _EST + 1, _DESIRED, _ERR, _ERR_RATE, _ERR_ACCEL, _SLIDING, _SENT)
FLAT_FAULT = "non-finite control output"  # the one fault a step reports (FLAT_NONFINITE set)

_LAW_KINDS = {"ssmc": LAW_SSMC, "smc": LAW_SMC, "pid": LAW_PID, "fuzzy": LAW_FUZZY}


def supports(kind: str, trajectory: object, drive_command: str = "voltage") -> bool:
    """Whether the compiled cycle covers this controller kind on this trajectory and drive type.

    Only the voltage-commanded drive: a current-commanded (CiA 402 CST) drive's front-end runs
    in the Python loop of :func:`spray_hil.simulator.simulate`; ``ssmc-literal`` in Python too.
    """
    return drive_command == "voltage" and kind in _LAW_KINDS and isinstance(trajectory, (StraightLine, Circle, ComparisonCurve, GreenhouseRows))


def reference_of(t_s: float, traj: int, p0: float, p1: float, p2: float, segments: Any) -> tuple[float, ...]:
    """The trajectory's sample tuple at t (what its ``sample`` wraps in a ReferenceSample)."""
    if traj == TRAJ_STRAIGHT:
        return straight_sample(t_s, p0, p1, p2)
    if traj == TRAJ_CIRCLE:
        return circle_sample(t_s, p0, p1)
    if traj == TRAJ_CURVE:
        return curve_sample(t_s, p0)
    return rows_sample(t_s, segments)


def _applied_code(code: int, sent_v: float, previous_v: float) -> float:
    """:func:`spray_hil.controller._applied` on the DriveOutput's value."""
    if code == OUT_LATCHED:
        return sent_v
    if code == OUT_HELD:
        return previous_v
    return 0.0


def _fg_row(cp: Any, at: int) -> tuple[float, ...]:
    """The 15 floats of an [F | G] row of the constants from ``at``."""
    return (cp[at], cp[at + 1], cp[at + 2], cp[at + 3], cp[at + 4], cp[at + 5], cp[at + 6], cp[at + 7], cp[at + 8],
            cp[at + 9], cp[at + 10], cp[at + 11], cp[at + 12], cp[at + 13], cp[at + 14])


def controller_cycle(
    cs: Any, cp: Any, segments: Any, table: Any, out: Any, t_ns: float, c_l: float, c_r: float, have_counts: bool,
    drive_l: int, drive_r: int, late_ns: float, next_late_ns: float,
) -> None:
    """:meth:`TrackingController.step` on arrays: counts (or none: ``have_counts`` False) → ``out``.

    ``drive_l``/``drive_r``: what each drive did at this SYNC (DriveOutput's values; LATCHED is
    what "as commanded" means). ``late_ns``: the sample's time after t_k (0: on the grid);
    ``next_late_ns``: the next SYNC's expected time after t_{k+1}. The first cycle after a reset
    (``cs[_STARTED]`` 0) needs counts: the caller checks.
    """
    fg = (cp[0], cp[1], cp[2], cp[3], cp[4], cp[5], cp[6], cp[7], cp[8], cp[9], cp[10], cp[11], cp[12], cp[13], cp[14])
    rad_per_count, motor_rad_per_count, wheel_per_motor = cp[_RAD_PER_COUNT], cp[_MOTOR_RAD_PER_COUNT], cp[_WHEEL_PER_MOTOR]
    r, b = cp[_R], cp[_B]
    law = int(cp[_LAW])
    # the voltage each drive applies from this SYNC on
    cs[_UACT_L] = _applied_code(drive_l, cs[_UACT_L], cs[_ULAST_L])
    cs[_UACT_R] = _applied_code(drive_r, cs[_UACT_R], cs[_ULAST_R])
    if not have_counts:
        # feedback lost: coast on the model, and advance a fractional "virtual count" so the
        # next real count is not double-counted
        zl = observer_propagate(fg, cs[0], cs[1], cs[2], cs[3], cs[_ULAST_L])
        zr = observer_propagate(fg, cs[4], cs[5], cs[6], cs[7], cs[_ULAST_R])
        v_l = cs[_CNT_L] + (zl[0] - cs[0]) / motor_rad_per_count
        v_r = cs[_CNT_R] + (zr[0] - cs[4]) / motor_rad_per_count
        px, py, pth = odometry_from_counts(
            cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH], v_l, v_r, cs[_CNT_L], cs[_CNT_R], motor_rad_per_count, wheel_per_motor, r, b
        )
        cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH] = px, py, pth
        cs[_CNT_L], cs[_CNT_R] = v_l, v_r
        cs[_GAP] += 1.0
    else:
        if cs[_STARTED] != 0.0:
            at = _GAINS + 4 * int(min(cs[_GAP], GAIN_HORIZON - 1))
            gain = (cp[at], cp[at + 1], cp[at + 2], cp[at + 3])
            since = _fg_row(cp, _INTERVALS + 15 * interval_index(late_ns - cs[_LATE], cp[_PERIOD_NS]))
            zl = observer_update(since, gain, cs[0], cs[1], cs[2], cs[3], c_l, rad_per_count, cs[_ULAST_L])
            zr = observer_update(since, gain, cs[4], cs[5], cs[6], cs[7], c_r, rad_per_count, cs[_ULAST_R])
            cs[_LATE] = late_ns
            px, py, pth = odometry_from_counts(
                cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH], c_l, c_r, cs[_CNT_L], cs[_CNT_R], motor_rad_per_count, wheel_per_motor, r, b
            )
            cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH] = px, py, pth
        else:
            zl = ((c_l + 0.5) * rad_per_count, 0.0, 0.0, 0.0)
            zr = ((c_r + 0.5) * rad_per_count, 0.0, 0.0, 0.0)
            cs[_LATE] = late_ns
            cs[_STARTED] = 1.0
        cs[_CNT_L], cs[_CNT_R] = c_l, c_r
        cs[_GAP] = 0.0
    cs[0], cs[1], cs[2], cs[3] = zl
    cs[4], cs[5], cs[6], cs[7] = zr
    ahead = _fg_row(cp, _INTERVALS + 15 * interval_index(next_late_ns - cs[_LATE], cp[_PERIOD_NS]))
    pl = observer_propagate(ahead, zl[0], zl[1], zl[2], zl[3], cs[_UACT_L])
    pr = observer_propagate(ahead, zr[0], zr[1], zr[2], zr[3], cs[_UACT_R])
    ref = reference_of(t_ns * 1e-9 + cp[_T], int(cp[_TRAJ]), cp[_TP0], cp[_TP1], cp[_TP2], segments)
    th_l, rate_l, accel_l, jerk_l, th_r, rate_r, accel_r, jerk_r, xe, ye, the = wheel_references(
        cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH], zl[0], zr[0], pl[0], pr[0],
        ref[1], ref[2], ref[3], ref[4], ref[5], ref[6], ref[7], ref[8], ref[9],
        wheel_per_motor, r, b, cp[_GK], cp[_GB], cp[_LOOK], cp[_MAX_NAV],
    )
    i_l = i_r = step_l = step_r = 0.0
    if law == LAW_SSMC or law == LAW_SMC:
        c1, c2, law_t, sp0, sp1, sp2, sgamma = cp[_C1], cp[_C2], cp[_LAW_T], cp[_SP0], cp[_SP1], cp[_SP2], cp[_SGAMMA]
        compensate, law_gain = cp[_COMPENSATE] != 0.0, cp[_LAW_GAIN]
        ueq_l, s_l = discrete_equivalent_of(
            th_l, rate_l, accel_l, jerk_l, pl[0], pl[1], pl[2], pl[3], c1, c2, law_t, sp0, sp1, sp2, sgamma, compensate
        )
        ueq_r, s_r = discrete_equivalent_of(
            th_r, rate_r, accel_r, jerk_r, pr[0], pr[1], pr[2], pr[3], c1, c2, law_t, sp0, sp1, sp2, sgamma, compensate
        )
        if law == LAW_SSMC:
            raw_l, raw_r = ssmc_voltage(ueq_l, s_l, law_gain), ssmc_voltage(ueq_r, s_r, law_gain)
        else:
            raw_l, raw_r = smc_voltage(ueq_l, s_l, law_gain), smc_voltage(ueq_r, s_r, law_gain)
    else:
        # IntegralFeedbackLaw.voltage of both wheels: feedback, u = fb + I [+ u_ff], then I's step
        q0, q1, q2, ki, ki_t, ff = cp[_Q0], cp[_Q1], cp[_Q2], cp[_KI], cp[_KI_T], cp[_FF] != 0.0
        a1, a2, a3, ac = cp[_A1], cp[_A2], cp[_A3], cp[_AC]
        s_l = s_r = 0.0
        e_l, e_r = th_l - pl[0], th_r - pr[0]
        if law == LAW_PID:
            fb_l, rf_l = pid_feedback_of(e_l, rate_l - pl[1], cs[_RATE_F_L], q2, q0, q1)
            fb_r, rf_r = pid_feedback_of(e_r, rate_r - pr[1], cs[_RATE_F_R], q2, q0, q1)
            cs[_RATE_F_L], cs[_RATE_F_R] = rf_l, rf_r
        else:
            fb_l = fuzzy_feedback_of(e_l, rate_l - pl[1], table, q0, q1, q2)
            fb_r = fuzzy_feedback_of(e_r, rate_r - pr[1], table, q0, q1, q2)
        raw_l = integral_law_voltage(fb_l, cs[_I_L], ff, rate_l, accel_l, jerk_l, a1, a2, a3, ac)
        raw_r = integral_law_voltage(fb_r, cs[_I_R], ff, rate_r, accel_r, jerk_r, a1, a2, a3, ac)
        cs[_BEFORE_L], cs[_BEFORE_R] = cs[_I_L], cs[_I_R]
        i_l, step_l = integrator_advance(cs[_I_L], ki, e_l, ki_t)
        i_r, step_r = integrator_advance(cs[_I_R], ki, e_r, ki_t)
    ul, ur, saturated, nonfinite = limit_pair(raw_l, raw_r, cp[_LIMIT])
    if law == LAW_PID or law == LAW_FUZZY:
        # IntegralFeedbackLaw.applied: the voltage actually sent decides the anti-windup (the raw
        # output as the law computed it, finite or not)
        cs[_I_L] = integrator_after_saturation(i_l, cs[_BEFORE_L], step_l, raw_l, ul)
        cs[_I_R] = integrator_after_saturation(i_r, cs[_BEFORE_R], step_r, raw_r, ur)
        cs[_STEP_L] = cs[_STEP_R] = 0.0
    if nonfinite:
        cs[_NONFINITE] += 1.0
        raw_l = raw_l if math.isfinite(raw_l) else 0.0
        raw_r = raw_r if math.isfinite(raw_r) else 0.0
    cs[_ULAST_L], cs[_ULAST_R] = cs[_UACT_L], cs[_UACT_R]
    cs[_UACT_L], cs[_UACT_R] = ul, ur
    out[_U], out[_U + 1] = ul, ur
    out[_POSE], out[_POSE + 1], out[_POSE + 2] = cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH]
    out[_POSE_ERR], out[_POSE_ERR + 1], out[_POSE_ERR + 2] = xe, ye, the
    for i in range(10):
        out[_REF + i] = ref[i]
    out[_SATURATED] = 1.0 if saturated else 0.0
    out[_NONFINITE_OUT] = 1.0 if nonfinite else 0.0
    _wheel_out(out, _WHEEL_L, zl, pl, th_l, rate_l, accel_l, s_l, ul, raw_l)
    _wheel_out(out, _WHEEL_R, zr, pr, th_r, rate_r, accel_r, s_r, ur, raw_r)


def _wheel_out(
    out: Any, at: int, z: tuple[float, float, float, float], pred: tuple[float, float, float, float],
    desired: float, rate: float, accel: float, sliding: float, sent: float, raw: float,
) -> None:
    """One wheel's estimate at t_k and its WheelInternals floats, as TrackingController.step forms them."""
    out[at], out[at + 1], out[at + 2], out[at + 3] = z
    out[at + _DESIRED], out[at + _ERR] = desired, desired - pred[0]
    out[at + _ERR_RATE], out[at + _ERR_ACCEL] = rate - pred[1], accel - pred[2]
    out[at + _SLIDING], out[at + _SENT], out[at + _RAW] = sliding, sent, raw


# every plain-float function the cycle reaches (numba compiles them into it)
HELPERS: tuple[Callable[..., Any], ...] = (
    observer_propagate, observer_update, interval_index, _fg_row, straight_sample, circle_sample, curve_sample, planar_sample, rows_sample,
    pose_along, _smoothstep5, square, navigation_of, tracking_error_of, wrap_angle, arc_wheel_displacements, feedforward_of,
    odometry_from_counts, odometry_increment, wheel_references, limit_pair, saturate_pair, discrete_equivalent_of,
    ssmc_voltage, smc_voltage, reference_of, model_feedforward_of, integral_law_voltage, integrator_advance,
    integrator_after_saturation, pid_feedback_of, fuzzy_feedback_of, lookup, _applied_code, _wheel_out,
)


def register_helpers() -> bool:
    """Make the cycle and its helpers callable from numba code; False without numba."""
    if not jit_available():  # also registers the plant's helpers (sinc, …) with numba
        return False
    from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]

    for helper in (*HELPERS, controller_cycle):
        register_jitable(helper)
    return True


@functools.cache
def compiled_controller_cycle() -> Callable[..., None] | None:
    """numba build of :func:`controller_cycle` (same source and bits), built or loaded from the cache
    at the first call, never in a control period; None without numba."""
    if not register_helpers():
        return None
    import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]

    kernel = types.FunctionType(controller_cycle.__code__, controller_cycle.__globals__, controller_cycle.__name__)
    kernel.__qualname__ = f"controller_cycle_{_fingerprint((controller_cycle, *HELPERS))}"
    vec, f64, i64 = numba.float64[::1], numba.float64, numba.int64
    # time and counts as floats: what Python's arithmetic makes of them (exact for integers below
    # 2**53), so a fractional count is used as the Python controller would, not truncated
    signature = numba.void(vec, vec, vec, vec, vec, f64, f64, f64, numba.boolean, i64, i64, f64, f64)
    dispatcher = numba.njit(signature, cache=True, fastmath=False, error_model="python")(kernel)
    # the compiled entry point of that one signature: the call skips the dispatcher's type matching
    entry: Callable[..., None] = dispatcher.overloads[signature.args].entry_point
    return entry


def controller_constants(ctrl: TrackingController, trajectory: object) -> tuple[list[float], list[float], list[float], list[float]]:
    """(controller state, controller constants, rows segment table, fuzzy surface) of a controller, as lists.

    The plant's slots of the constants are left 0 (:func:`spray_hil.offline_kernel.kernel_constants` fills them).
    """
    if not supports(ctrl.kind, trajectory, ctrl.cfg.drive.command):
        raise ValueError(f"compiled controller: controller {ctrl.kind!r} on {type(trajectory).__name__} with drive.command "
                         f"{ctrl.cfg.drive.command!r} runs in Python")
    cs = [0.0] * N_STATE
    obs_l, obs_r = ctrl.observers
    cs[_Z_L:_Z_L + 4], cs[_Z_R:_Z_R + 4] = obs_l.get_state(), obs_r.get_state()
    cs[_CNT_L], cs[_CNT_R] = float(ctrl._counts[0]), float(ctrl._counts[1])
    cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH] = ctrl.pose.x_m, ctrl.pose.y_m, ctrl.pose.theta_rad
    cs[_ULAST_L], cs[_ULAST_R] = ctrl._u_last
    cs[_UACT_L], cs[_UACT_R] = ctrl._u_active
    cs[_STARTED] = 1.0 if ctrl._started else 0.0
    cp = [0.0] * N_PAR
    cp[_FG:_FG + 15] = obs_l._fg
    cs[_GAP] = float(obs_l.gap)
    cp[_GAINS:_INTERVALS] = [k for row in obs_l.gains for k in row]
    cp[_INTERVALS:] = [v for row in obs_l.intervals for v in row]
    cs[_LATE] = float(ctrl._late_ns)
    cp[_RAD_PER_COUNT] = obs_l._rad_per_count
    cp[_MOTOR_RAD_PER_COUNT], cp[_WHEEL_PER_MOTOR] = ctrl._motor_rad_per_count, ctrl._wheel_per_motor
    cp[_R], cp[_B], cp[_T], cp[_PERIOD_NS] = ctrl._r, ctrl._b, ctrl._t, float(ctrl.period_ns)
    cp[_GK], cp[_GB], cp[_LOOK], cp[_MAX_NAV] = ctrl._guidance_par
    cp[_LIMIT] = ctrl._limit
    law = ctrl.laws[0]
    cp[_LAW] = float(_LAW_KINDS[ctrl.kind])
    table = [0.0]
    if isinstance(law, (SmoothSlidingMode, ConventionalSlidingMode)):
        cp[_C1], cp[_C2], cp[_LAW_T] = law.c1, law.c2, law._t
        cp[_SP0], cp[_SP1], cp[_SP2] = law._sphi
        cp[_SGAMMA], cp[_COMPENSATE] = law._sgamma, float(law.compensate)
        cp[_LAW_GAIN] = law.gamma_d if isinstance(law, SmoothSlidingMode) else law.beta
    else:
        assert isinstance(law, IntegralFeedbackLaw)
        if isinstance(law, PidController):
            cp[_Q0], cp[_Q1], cp[_Q2] = law.kp, law.kd, law._alpha
        else:
            assert isinstance(law, FuzzyController)
            cp[_Q0], cp[_Q1], cp[_Q2] = law._inv_e, law._inv_de, law.output_scale_v
            table = list(law._table)
        integrator = law._integrator
        cp[_KI], cp[_KI_T], cp[_FF] = integrator.gain, integrator.period_s, float(law.feedforward)
        k = law.model.coeffs
        cp[_A1], cp[_A2], cp[_A3], cp[_AC] = k.a1, k.a2, k.a3, k.c
        for wheel, slot in ((ctrl.laws[0], _I_L), (ctrl.laws[1], _I_R)):
            assert isinstance(wheel, IntegralFeedbackLaw)
            w = wheel._integrator
            cs[slot], cs[slot + 1], cs[slot + 2] = w.value, w._before, w._step
            cs[slot + 3] = wheel._rate_f if isinstance(wheel, PidController) else 0.0
    segments = [0.0]
    if isinstance(trajectory, StraightLine):
        cp[_TRAJ], cp[_TP0], cp[_TP1], cp[_TP2] = TRAJ_STRAIGHT, trajectory.x0_m, trajectory.y_m, trajectory.speed_m_s
    elif isinstance(trajectory, Circle):
        cp[_TRAJ], cp[_TP0], cp[_TP1] = TRAJ_CIRCLE, trajectory.radius_m, trajectory.speed_m_s
    elif isinstance(trajectory, ComparisonCurve):
        cp[_TRAJ], cp[_TP0] = TRAJ_CURVE, trajectory.time_scale
    else:
        assert isinstance(trajectory, GreenhouseRows)
        cp[_TRAJ], segments = TRAJ_ROWS, list(trajectory.segments)
    return cs, cp, segments, table


class CompiledController:
    """:class:`~spray_hil.controller.TrackingController`'s interface, its cycle one compiled call.

    The state is the kernel's arrays; the constants come from a TrackingController built from the
    same configuration (the same constructors, Riccati solution and law tuning). ``step`` returns
    the same :class:`~spray_hil.controller.ControlOutput`, bit for bit. Built only where
    :func:`supports` holds and numba is installed (:func:`make_controller` chooses).
    """

    def __init__(self, cfg: Config, trajectory: Trajectory, initial_pose: Pose) -> None:
        kernel = compiled_controller_cycle()  # compiled (or loaded from numba's cache) here, not in a period
        if kernel is None:
            raise ValueError("compiled controller: numba is not installed (pip install numba); use TrackingController")
        template = TrackingController(cfg, trajectory, initial_pose)
        cs, cp, segments, table = controller_constants(template, trajectory)
        self.cfg = cfg
        self.kind: ControllerKind = cfg.controller.kind
        self.period_ns = cfg.controller.period_ns
        self.trajectory = trajectory
        self._initial_pose = initial_pose
        self._rad_per_count = cp[_RAD_PER_COUNT]
        self._cs = np.array(cs, np.float64)
        self._cp = np.array(cp, np.float64)
        self._segments = np.array(segments, np.float64)
        self._table = np.array(table, np.float64)
        self._out = np.zeros(N_OUT, np.float64)
        # the arrays bound once: a cycle is one call with the cycle's own six arguments
        self._cycle = functools.partial(kernel, self._cs, self._cp, self._segments, self._table, self._out)
        self._floats = self._out.tolist
        self._started = False
        self.reset((0, 0))

    def kernel_arrays(self) -> tuple[Any, Any, Any, Any, Any]:
        """The cycle's arrays, ``(state, constants, segments, fuzzy table, output)``: a compiled caller
        that runs :func:`controller_cycle` on them (spray_hil/cycle_kernel.py) steps this controller."""
        return self._cs, self._cp, self._segments, self._table, self._out

    @property
    def started(self) -> bool:
        """Whether a cycle with counts has run since the last reset."""
        return self._started

    @property
    def pose(self) -> Pose:
        """The odometry estimate at the last cycle's t_k."""
        cs = self._cs
        return Pose(float(cs[_POSE_X]), float(cs[_POSE_Y]), float(cs[_POSE_TH]))

    def reset(self, counts: tuple[int, int], pose: Pose | None = None) -> None:
        """Start (or restart) from these counts at a known pose; all voltages zero (TrackingController.reset)."""
        p = self._initial_pose if pose is None else pose
        cs = self._cs
        cs[:] = 0.0  # laws' integrators and filters, voltages, the started flag
        rpc = self._rad_per_count
        cs[_Z_L], cs[_Z_R] = (counts[0] + 0.5) * rpc, (counts[1] + 0.5) * rpc
        cs[_CNT_L], cs[_CNT_R] = counts
        cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH] = p.x_m, p.y_m, p.theta_rad
        self._started = False

    def hold_zero(self) -> None:
        """Safe state: the committed voltages are zero from now on (the drives were told so)."""
        cs = self._cs
        cs[_ULAST_L] = cs[_ULAST_R] = cs[_UACT_L] = cs[_UACT_R] = 0.0

    def step(self, t_ns: int, counts: tuple[int, int] | None,
             drive_output: tuple[DriveOutput, DriveOutput] | None = None, late_ns: float = 0,
             next_late_ns: float = 0) -> ControlOutput:
        """One cycle, as :meth:`TrackingController.step` (``counts=None``: the feedback was lost)."""
        return output_of_flat(self.step_flat(t_ns, counts, drive_output, late_ns, next_late_ns))

    def step_flat(self, t_ns: int, counts: tuple[int, int] | None,
                  drive_output: tuple[DriveOutput, DriveOutput] | None = None, late_ns: float = 0,
                  next_late_ns: float = 0) -> list[float]:
        """:meth:`step`'s output as its numbers (the ``FLAT_*`` layout), no objects: the real-time loop's
        step, which reads a few of them and hands them all to the state row."""
        d_l, d_r = (OUT_LATCHED, OUT_LATCHED) if drive_output is None else drive_output
        if counts is not None:
            self._cycle(t_ns, counts[0], counts[1], True, d_l, d_r, late_ns, next_late_ns)
            self._started = True
        elif self._started:
            self._cycle(t_ns, 0, 0, False, d_l, d_r, late_ns, next_late_ns)
        else:
            raise ValueError("the first cycle needs encoder counts")
        return self._floats()


def output_of_flat(o: list[float]) -> ControlOutput:
    """The ControlOutput whose numbers these are (the ``FLAT_*`` layout)."""
    left = WheelInternals(WheelEstimate(o[20], o[21], o[22], o[23]), o[24], o[25], o[26], o[27], o[28], o[29], o[30])
    right = WheelInternals(WheelEstimate(o[31], o[32], o[33], o[34]), o[35], o[36], o[37], o[38], o[39], o[40], o[41])
    return ControlOutput(
        (o[0], o[1]), Pose(o[2], o[3], o[4]), (o[5], o[6], o[7]),
        ReferenceSample(o[8], o[9], o[10], o[11], o[12], o[13], o[14], o[15], o[16], o[17]),
        left, right, o[18] != 0.0, FLAT_FAULT if o[19] != 0.0 else "",
    )


def flat_output(out: ControlOutput) -> list[float]:
    """The numbers of ``out`` in the ``FLAT_*`` layout (:func:`output_of_flat`'s inverse): the Python
    controller's output for the loop's flat step."""
    r = out.reference
    o = [*out.voltage_v, out.pose.x_m, out.pose.y_m, out.pose.theta_rad, *out.pose_error,
         r.t_s, r.x_m, r.y_m, r.theta_rad, r.v_m_s, r.omega_rad_s, r.dv_m_s2, r.domega_rad_s2, r.ddv_m_s3, r.ddomega_rad_s3,
         1.0 if out.saturated else 0.0, 1.0 if out.fault else 0.0]
    for w in (out.left, out.right):
        e = w.estimate
        o += (e.angle_rad, e.speed_rad_s, e.accel_rad_s2, e.disturbance_v, w.desired_angle_rad, w.error_rad,
              w.error_rate_rad_s, w.error_accel_rad_s2, w.sliding_s, w.voltage_v, w.unsaturated_v)
    return o


def flat_step(controller: AnyController) -> Callable[..., list[float]]:
    """``controller``'s step with the flat output: the compiled one's own, the Python one's flattened."""
    if isinstance(controller, CompiledController):
        return controller.step_flat
    step = controller.step

    def stepped(t_ns: int, counts: tuple[int, int] | None,
                drive_output: tuple[DriveOutput, DriveOutput] | None = None, late_ns: float = 0,
                next_late_ns: float = 0) -> list[float]:
        return flat_output(step(t_ns, counts, drive_output, late_ns, next_late_ns))
    return stepped


AnyController = TrackingController | CompiledController


def make_controller(cfg: Config, trajectory: Trajectory, initial_pose: Pose, compiled: bool | None = None) -> AnyController:
    """The HIL loop's controller: compiled where numba is installed and :func:`supports` covers the
    configuration (``compiled=None``), else (or ``compiled=False``) the Python TrackingController."""
    if compiled is False or not supports(cfg.controller.kind, trajectory, cfg.drive.command):
        if compiled:
            raise ValueError(f"compiled controller: no compiled cycle for {cfg.controller.kind!r} on "
                             f"{type(trajectory).__name__} with drive.command {cfg.drive.command!r}")
        return TrackingController(cfg, trajectory, initial_pose)
    if compiled_controller_cycle() is None:
        if compiled:
            raise ValueError("compiled controller: numba is not installed (pip install numba)")
        return TrackingController(cfg, trajectory, initial_pose)
    return CompiledController(cfg, trajectory, initial_pose)
