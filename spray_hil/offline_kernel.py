"""The offline closed loop as one compiled kernel: controller, plant and disturbances, no Python per cycle.

:func:`spray_hil.simulator.simulate` spends most of a cycle in the interpreter:
building the controller's value objects, calling methods, crossing into the
plant's compiled inner loop. :func:`run_cycles` runs whole stretches of the
loop in one numba call instead. It is not a second controller: it composes the
same plain-float functions that :class:`~spray_hil.controller.TrackingController`
calls every period (``observer_update``/``observer_propagate``,
``odometry_from_counts``, the trajectory's ``*_sample``, ``wheel_references``,
``discrete_equivalent_of`` with ``ssmc_voltage``/``smc_voltage``,
``limit_pair``) and the plant's own :func:`spray_hil.plant._advance`, in the
order of the simulator's loop (docs/design.md §1). Compiled without fast-math
or FMA contraction, with the libm transcendentals CPython calls, it gives the
same bits as the Python loop; the HIL loop keeps calling the controller, so a
lockstep HIL run still equals the offline simulator bit for bit.

What stays in Python: building the controller and the plant (their constants
come from the same constructors), the plant's :meth:`~spray_hil.plant.RobotPlant.refresh`
(a new matrix exponential when the tank has drained 0.25 L, the next seeded
white-noise block), progress callbacks, and the path errors and metrics after
the run. The kernel returns to Python for each of those and resumes where it
stopped (cycle k, physics substep j).

Covered: every law of the comparison (``ssmc``, ``smc``, ``pid``, ``fuzzy``) on every
scenario. The baselines' integrator, its anti-windup memory and the PID's derivative
filter are floats of the controller state; the fuzzy surface is the same lookup table
(:func:`spray_hil.fuzzy.surface`) as an array, interpolated by the same
:func:`~spray_hil.fuzzy.lookup`. Only the demonstration-only ``ssmc-literal`` runs in
the Python loop (:func:`supports` says which). The kernel also counts the cycles whose
law output was not finite (:func:`run_offline_counted`), what the controller reports as
the fault "non-finite control output".
"""

from __future__ import annotations

import functools
import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spray_hil.controller import TrackingController, limit_pair, odometry_from_counts, saturate_pair, wheel_references
from spray_hil.fuzzy import FuzzyController, fuzzy_feedback_of, lookup
from spray_hil.guidance import feedforward_of, navigation_of
from spray_hil.kinematics import arc_wheel_displacements, odometry_increment, tracking_error_of, wrap_angle
from spray_hil.observer import observer_propagate, observer_update
from spray_hil.pid import (
    IntegralFeedbackLaw, PidController, feedforward_of as model_feedforward_of, integral_law_voltage, integrator_advance,
    integrator_after_saturation, pid_feedback_of,
)
from spray_hil.plant import _CMD_L, _CMD_R, _PTH, _PX, _PY, RobotPlant, _advance, _fingerprint, command_quantized, compiled_advance
from spray_hil.sliding_mode import SmoothSlidingMode, ConventionalSlidingMode, discrete_equivalent_of, smc_voltage, ssmc_voltage
from spray_hil.trajectories import (
    Circle, ComparisonCurve, GreenhouseRows, StraightLine, _smoothstep5, circle_sample, curve_sample, planar_sample,
    pose_along, rows_sample, square, straight_sample,
)

TRACE_COLUMNS = 16  # the layout of spray_hil.simulator.TraceRecorder: t, pose, ref, path, u, i, s, ω

LAW_SSMC, LAW_SMC, LAW_PID, LAW_FUZZY = 0, 1, 2, 3
TRAJ_STRAIGHT, TRAJ_CIRCLE, TRAJ_CURVE, TRAJ_ROWS = 0, 1, 2, 3

# controller state (floats; counts are exact integers below 2**53)
_Z_L, _Z_R = 0, 4  # observer states [θ, θ′, θ″, d]
_CNT_L, _CNT_R, _POSE_X, _POSE_Y, _POSE_TH, _ULAST_L, _ULAST_R, _UACT_L, _UACT_R, _STARTED = range(8, 18)
# the baselines per wheel: integrator, its value before the last step, that step, PID derivative filter
_I_L, _BEFORE_L, _STEP_L, _RATE_F_L, _I_R, _BEFORE_R, _STEP_R, _RATE_F_R = range(18, 26)
_NONFINITE = 26  # cycles whose law output was not finite (sent as 0 V)
N_STATE = 27
# controller constants: observer [F | G] rows (15), Kalman gain (4), then scalars
_FG, _GAIN = 0, 15
(
    _RAD_PER_COUNT, _MOTOR_RAD_PER_COUNT, _WHEEL_PER_MOTOR, _R, _B, _T, _PERIOD_NS, _GK, _GB, _LOOK, _MAX_NAV, _LIMIT,
    _LAW, _C1, _C2, _LAW_T, _SP0, _SP1, _SP2, _SGAMMA, _COMPENSATE, _LAW_GAIN, _TRAJ, _TP0, _TP1, _TP2,
    _RESOLUTION, _SUPPLY, _COUNTS_PER_RAD, _SUBSTEPS,
    # baselines: PID (kp, kd, α) or fuzzy (1/E, 1/DE, U), then the integral gain, its period,
    # feed-forward on/off and the nominal model's A1, A2, A3, C
    _Q0, _Q1, _Q2, _KI, _KI_T, _FF, _A1, _A2, _A3, _AC,
) = range(19, 59)
N_PAR = 59

_LAW_KINDS = {"ssmc": LAW_SSMC, "smc": LAW_SMC, "pid": LAW_PID, "fuzzy": LAW_FUZZY}


def supports(kind: str, trajectory: object, drive_command: str = "voltage") -> bool:
    """Whether :func:`run_cycles` covers this controller kind on this trajectory and drive type.

    Only the voltage-commanded drive: a current-commanded (CiA 402 CST) drive's front-end runs
    in the Python loop of :func:`spray_hil.simulator.simulate`.
    """
    return drive_command == "voltage" and kind in _LAW_KINDS and isinstance(trajectory, (StraightLine, Circle, ComparisonCurve, GreenhouseRows))


def _reference(t_s: float, traj: int, p0: float, p1: float, p2: float, segments: Any) -> tuple[float, ...]:
    if traj == TRAJ_STRAIGHT:
        return straight_sample(t_s, p0, p1, p2)
    if traj == TRAJ_CIRCLE:
        return circle_sample(t_s, p0, p1)
    if traj == TRAJ_CURVE:
        return curve_sample(t_s, p0)
    return rows_sample(t_s, segments)


def run_cycles(
    k: int, j: int, resume: bool, stop: int, cs: Any, cp: Any, segments: Any, table: Any, x: Any, aux: Any, par: Any,
    soil: Any, white: Any, trace: Any,
) -> tuple[int, int, bool]:
    """Cycles k … stop−1 of the offline loop; ``resume``: cycle k's controller has run, its plant step is at substep j.

    Returns (k, j, refresh): (stop, 0, False) when done, or the cycle and substep at
    which the plant needs :meth:`~spray_hil.plant.RobotPlant.refresh` before resuming.
    ``cs`` is the controller state, ``cp`` its constants (layout above), ``table`` the
    fuzzy surface (unused by the other laws), ``trace`` the (n, TRACE_COLUMNS) buffer.
    Lists (pure Python) or float64 arrays (compiled).
    """
    fg = (cp[0], cp[1], cp[2], cp[3], cp[4], cp[5], cp[6], cp[7], cp[8], cp[9], cp[10], cp[11], cp[12], cp[13], cp[14])
    gain = (cp[_GAIN], cp[_GAIN + 1], cp[_GAIN + 2], cp[_GAIN + 3])
    rad_per_count, motor_rad_per_count, wheel_per_motor = cp[_RAD_PER_COUNT], cp[_MOTOR_RAD_PER_COUNT], cp[_WHEEL_PER_MOTOR]
    r, b, t_ahead, period_ns = cp[_R], cp[_B], cp[_T], int(cp[_PERIOD_NS])
    gk, gb, look, max_nav, limit = cp[_GK], cp[_GB], cp[_LOOK], cp[_MAX_NAV], cp[_LIMIT]
    law, c1, c2, law_t = int(cp[_LAW]), cp[_C1], cp[_C2], cp[_LAW_T]
    sp0, sp1, sp2, sgamma, compensate, law_gain = cp[_SP0], cp[_SP1], cp[_SP2], cp[_SGAMMA], cp[_COMPENSATE] != 0.0, cp[_LAW_GAIN]
    traj, tp0, tp1, tp2 = int(cp[_TRAJ]), cp[_TP0], cp[_TP1], cp[_TP2]
    resolution, supply, counts_per_rad, substeps = cp[_RESOLUTION], cp[_SUPPLY], cp[_COUNTS_PER_RAD], int(cp[_SUBSTEPS])
    q0, q1, q2, ki, ki_t, ff = cp[_Q0], cp[_Q1], cp[_Q2], cp[_KI], cp[_KI_T], cp[_FF] != 0.0
    a1, a2, a3, ac = cp[_A1], cp[_A2], cp[_A3], cp[_AC]
    while k < stop:
        if not resume:
            # --- controller cycle k (TrackingController.step with counts) ---
            c_l = math.floor(x[0] * counts_per_rad)
            c_r = math.floor(x[1] * counts_per_rad)
            if cs[_STARTED] != 0.0:
                zl = observer_update(fg, gain, cs[0], cs[1], cs[2], cs[3], c_l, rad_per_count, cs[_ULAST_L])
                zr = observer_update(fg, gain, cs[4], cs[5], cs[6], cs[7], c_r, rad_per_count, cs[_ULAST_R])
                px, py, pth = odometry_from_counts(
                    cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH], c_l, c_r, cs[_CNT_L], cs[_CNT_R], motor_rad_per_count, wheel_per_motor, r, b
                )
                cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH] = px, py, pth
            else:
                zl = ((c_l + 0.5) * rad_per_count, 0.0, 0.0, 0.0)
                zr = ((c_r + 0.5) * rad_per_count, 0.0, 0.0, 0.0)
                cs[_STARTED] = 1.0
            cs[0], cs[1], cs[2], cs[3] = zl
            cs[4], cs[5], cs[6], cs[7] = zr
            cs[_CNT_L], cs[_CNT_R] = c_l, c_r
            pl = observer_propagate(fg, zl[0], zl[1], zl[2], zl[3], cs[_UACT_L])
            pr = observer_propagate(fg, zr[0], zr[1], zr[2], zr[3], cs[_UACT_R])
            t_ns = k * period_ns
            ref = _reference(t_ns * 1e-9 + t_ahead, traj, tp0, tp1, tp2, segments)
            th_l, rate_l, accel_l, jerk_l, th_r, rate_r, accel_r, jerk_r, _xe, _ye, _the = wheel_references(
                cs[_POSE_X], cs[_POSE_Y], cs[_POSE_TH], zl[0], zr[0], pl[0], pr[0],
                ref[1], ref[2], ref[3], ref[4], ref[5], ref[6], ref[7], ref[8], ref[9],
                wheel_per_motor, r, b, gk, gb, look, max_nav,
            )
            i_l = i_r = step_l = step_r = 0.0
            if law == LAW_SSMC or law == LAW_SMC:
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
            ul, ur, _saturated, nonfinite = limit_pair(raw_l, raw_r, limit)
            if nonfinite:
                cs[_NONFINITE] += 1.0
            if law == LAW_PID or law == LAW_FUZZY:
                # IntegralFeedbackLaw.applied: the voltage actually sent decides the anti-windup
                cs[_I_L] = integrator_after_saturation(i_l, cs[_BEFORE_L], step_l, raw_l, ul)
                cs[_I_R] = integrator_after_saturation(i_r, cs[_BEFORE_R], step_r, raw_r, ur)
                cs[_STEP_L] = cs[_STEP_R] = 0.0
            cs[_ULAST_L], cs[_ULAST_R] = cs[_UACT_L], cs[_UACT_R]
            cs[_UACT_L], cs[_UACT_R] = ul, ur
            # --- the simulator's trace row, then the plant gets the command of cycle k−1 ---
            t_s = t_ns * 1e-9
            rt = _reference(t_s, traj, tp0, tp1, tp2, segments)
            row = trace[k]
            row[0], row[1], row[2], row[3] = t_s, aux[_PX], aux[_PY], aux[_PTH]
            row[4], row[5], row[6], row[7] = rt[1], rt[2], rt[3], 0.0
            row[8], row[9], row[10], row[11] = ul, ur, x[4], x[5]
            row[12], row[13], row[14], row[15] = s_l, s_r, x[2], x[3]
            aux[_CMD_L] = command_quantized(cs[_ULAST_L], resolution, supply)
            aux[_CMD_R] = command_quantized(cs[_ULAST_R], resolution, supply)
        resume = False
        j = _advance(x, aux, par, soil, white, j, substeps)
        if j < substeps:
            return k, j, True
        j = 0
        k += 1
    return k, 0, False


_HELPERS: tuple[Callable[..., Any], ...] = (
    observer_propagate, observer_update, straight_sample, circle_sample, curve_sample, planar_sample, rows_sample,
    pose_along, _smoothstep5, square, navigation_of, tracking_error_of, wrap_angle, arc_wheel_displacements, feedforward_of,
    odometry_from_counts, wheel_references, limit_pair, saturate_pair, discrete_equivalent_of, ssmc_voltage, smc_voltage,
    command_quantized, _advance, _reference, model_feedforward_of, integral_law_voltage, integrator_advance,
    integrator_after_saturation, pid_feedback_of, fuzzy_feedback_of, lookup,
)


@functools.cache
def compiled_run_cycles() -> Callable[..., tuple[int, int, bool]] | None:
    """numba build of :func:`run_cycles` (same source and bits, built once per process), or None without numba."""
    if compiled_advance() is None:  # also registers the plant's helpers with numba
        return None
    import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]
    from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]

    for helper in _HELPERS:
        register_jitable(helper)
    kernel = types.FunctionType(run_cycles.__code__, run_cycles.__globals__, run_cycles.__name__)
    kernel.__qualname__ = f"run_cycles_{_fingerprint((run_cycles, *_HELPERS))}"
    compiled: Callable[..., tuple[int, int, bool]] = numba.njit(cache=True, fastmath=False, error_model="python")(kernel)
    return compiled


def kernel_constants(
    ctrl: TrackingController, plant: RobotPlant, trajectory: object
) -> tuple[list[float], list[float], list[float], list[float]]:
    """(controller state, controller constants, rows segment table, fuzzy surface) of a controller and a plant, as lists."""
    if not supports(ctrl.kind, trajectory, ctrl.cfg.drive.command):
        raise ValueError(f"offline kernel: controller {ctrl.kind!r} on {type(trajectory).__name__} with drive.command "
                         f"{ctrl.cfg.drive.command!r} runs in the Python loop")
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
    cp[_GAIN:_GAIN + 4] = obs_l._k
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
    cp[_RESOLUTION], cp[_SUPPLY], cp[_COUNTS_PER_RAD] = plant.command_limits
    cp[_SUBSTEPS] = float(plant.substeps)
    return cs, cp, segments, table


def run_offline(
    ctrl: TrackingController, plant: RobotPlant, trajectory: object, n: int,
    progress: Callable[[int, int], None] | None = None, compiled: bool = True,
) -> NDArray[np.float64]:
    """n cycles of the simulator's loop; returns the (n, TRACE_COLUMNS) trace, rows as TraceRecorder's.

    ``compiled=False`` runs the same source in pure Python (slow; for tests). The
    plant must then be built with ``jit=False``, otherwise with the compiled inner loop.
    """
    return run_offline_counted(ctrl, plant, trajectory, n, progress, compiled)[0]


def run_offline_counted(
    ctrl: TrackingController, plant: RobotPlant, trajectory: object, n: int,
    progress: Callable[[int, int], None] | None = None, compiled: bool = True,
) -> tuple[NDArray[np.float64], int]:
    """:func:`run_offline` and the number of cycles whose law output was not finite (sent as 0 V)."""
    kernel = compiled_run_cycles() if compiled else run_cycles
    if kernel is None:
        raise ValueError("offline kernel: numba is not installed (pip install numba), use the Python loop")
    if plant.jit != compiled:
        raise ValueError(f"offline kernel: compiled={compiled} needs a plant built with jit={compiled}")
    cs_l, cp_l, seg_l, table_l = kernel_constants(ctrl, plant, trajectory)
    store: Callable[[list[float]], Any] = (lambda v: np.array(v, np.float64)) if compiled else list
    cs, cp, segments, table = store(cs_l), store(cp_l), store(seg_l), store(table_l)
    trace = np.full((max(n, 1), TRACE_COLUMNS), np.nan)
    x, aux = plant.kernel_state()
    every = max(1, n // 100)
    k = j = 0
    resume = False
    while k < n:
        # the Python loop reports after cycles 0, every, 2·every, …: stop just after each
        stop = min(n, (k + every - 1) // every * every + 1) if progress is not None else n
        par, soil, white = plant.kernel_tables()
        k, j, resume = kernel(k, j, resume, stop, cs, cp, segments, table, x, aux, par, soil, white, trace)
        if resume:
            plant.refresh()
        elif progress is not None and (k - 1) % every == 0:
            progress(k - 1, n)
    plant.kernel_done(x)
    return trace[:n], int(cs[_NONFINITE])
