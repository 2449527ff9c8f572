"""The physical robot: two drives, gearboxes, body, tank and soil — one implementation.

Both the offline simulator and the virtual drive endpoint step this class, so the
physics exists once (docs/design.md §1). State of the drive train (motor side)::

    x = [θL, θR, ωL, ωR, iL, iR]         motor angles, speeds, armature currents
    La·i̇  = u − Ra·i − Ke·ω               (armature, per motor)
    M·ω̇   = Kt·i − B·ω − τ_load            (M couples the wheels through the body)

M = J_rotor·I + (J_wheel·I + M_body)/N² (:func:`spray_hil.motor.motor_inertia_matrix`).
Over a physics step the voltages and load torques are held, and the linear part
is integrated exactly (matrix exponential of the augmented system), so the
electrical pole near −6236 s⁻¹ costs no stability whatever the step. Load torques
(rolling resistance, Coulomb friction, soil, the paper's disturbances, slosh) are
re-evaluated every physics step; ``physics.substeps`` sets how many per control
period. The drive's current limit acts like the fast inner current loop of a real
servo drive: the applied voltage is clamped to Ke·ω ± Ra·I_max (and the supply).

The pose follows the wheels without slip by the exact arc of
:func:`spray_hil.kinematics.odometry_increment`.

Speed. One control period is ``substeps`` physics steps of plain float arithmetic
in :func:`_advance` (no per-step arrays). The angles do not feed back (columns 0
and 1 of Φ are unit vectors), so the ZOH update is the 4×8 block on
[ωL, ωR, iL, iR, uL, uR, τL, τR] plus the angle increments, summed left to right
in that order: the result is the same on every machine (a BLAS matrix product
may use FMA and another order depending on the CPU). With ``jit=True`` (the
default when numba is installed) :func:`_advance` is compiled by numba from the
same source and gives the same bits: no fast-math, no FMA contraction, the
libm transcendentals that CPython calls.
"""

from __future__ import annotations

import functools
import hashlib
import math
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from spray_hil.config import Config, DisturbanceConfig, MotorConfig
from spray_hil.disturbances import SOIL_MODES, Disturbances, soil_sum, time_torques, white_slot
from spray_hil.errors import ConfigError, SprayHilError
from spray_hil.kinematics import Pose, odometry_increment, sinc
from spray_hil.motor import motor_inertia_matrix
from spray_hil.tank import SloshCoefficients, drained_per_step_l, slosh_loads, tank_step

_SPRAYING_SPEED_M_S = 0.05
_REDISCRETIZE_LITRES = 0.25
_PREDICT_STEPS = 400  # physics substeps ahead a re-discretization is prepared by prefetch()

# aux: the plant's float state besides x
(
    _PX, _PY, _PTH, _TRAVEL_L, _TRAVEL_R, _TIME, _V_PREV, _LIQUID, _LONG, _LONG_RATE, _LAT, _LAT_RATE, _UL, _UR, _CMD_L, _CMD_R,
    _WHITE_BLOCK,
) = range(17)
_N_AUX = 17
# par: the model's constants; first the ZOH block, 6 rows × 8 coefficients of [ωL, ωR, iL, iR, uL, uR, τL, τR]:
# the new ωL, ωR, iL, iR, then the increments of θL, θR
_PHI = 0
(
    _ROLLING, _DISCRETIZED_L, _KE_L, _KE_R, _HEAD_L, _HEAD_R, _S0, _COULOMB, _W2M, _R, _B, _N, _NB, _DT,
    _HAS_TANK, _SLOSH, _DRAIN, _DENSITY, _FRACTION, _OMEGA, _TWO_ZETA, _OFFSET, _DRAINED, _NEG_W2, _TWO_ZW,
    _SOIL_AMP, _WHITE_STD, _WHITE_PERIOD, _CONSTANT, _SINE_AMP, _SINE_W,
) = range(48, 79)
_N_PAR = 79


def mismatched_motor(motor: MotorConfig, mismatch: float) -> MotorConfig:
    """The right motor of a mismatched pair: Kt, Ke scaled by (1+x), Ra by (1−x)."""
    return motor.model_copy(
        update={
            "torque_constant_n_m_per_a": motor.torque_constant_n_m_per_a * (1.0 + mismatch),
            "back_emf_v_s_per_rad": motor.back_emf_v_s_per_rad * (1.0 + mismatch),
            "resistance_ohm": motor.resistance_ohm * (1.0 - mismatch),
        }
    )


@dataclass(frozen=True, slots=True)
class PlantSnapshot:
    """Everything observable about the plant at one instant (for logs and figures)."""

    t_s: float
    pose: Pose
    motor_angle_rad: tuple[float, float]
    motor_speed_rad_s: tuple[float, float]
    current_a: tuple[float, float]
    applied_voltage_v: tuple[float, float]
    liquid_l: float


@dataclass(frozen=True, slots=True)
class PlantState:
    """A copy of the plant's evolving state (:meth:`RobotPlant.save`), for :meth:`RobotPlant.restore`."""

    x: Any
    aux: Any
    white: Any
    white_next: Any
    par: list[float]
    par_k: Any
    discretized_next: Any


@dataclass(frozen=True, slots=True)
class DriveConstants:
    """Per-drive constants of the power stage and the shaft loads (left, right where they differ)."""

    back_emf_v_s_per_rad: tuple[float, float]
    headroom_v: tuple[float, float]  # Ra·I_max: the current limit as a voltage band around the back EMF
    smoothing_rad_s: float  # motor speed over which rolling resistance builds up (tanh)
    coulomb_n_m: float
    wheel_to_motor: float  # wheel-axle torque → motor shaft, 1/(N·η)

    @classmethod
    def of(cls, cfg: Config, motors: tuple[MotorConfig, MotorConfig]) -> "DriveConstants":
        n, limit = cfg.drive.gear_ratio, cfg.drive.current_limit_a
        return cls(
            (motors[0].back_emf_v_s_per_rad, motors[1].back_emf_v_s_per_rad),
            (motors[0].resistance_ohm * limit, motors[1].resistance_ohm * limit),
            cfg.robot.rolling_speed_smoothing_rad_s * n, cfg.motor.coulomb_friction_n_m, 1.0 / (n * cfg.drive.gear_efficiency),
        )


def power_stage_v(command_v: float, back_emf_v_s_per_rad: float, speed_rad_s: float, headroom_v: float) -> float:
    """The voltage the drive applies: its current limit keeps it within Ke·ω ± Ra·I_max."""
    emf = back_emf_v_s_per_rad * speed_rad_s
    return min(max(command_v, emf - headroom_v), emf + headroom_v)


def shaft_load_n_m(
    wheel_load_n_m: float, rolling_n_m: float, speed_rad_s: float, smoothing_rad_s: float, wheel_to_motor: float, coulomb_n_m: float
) -> float:
    """Load torque at a motor shaft: wheel-axle load plus rolling resistance through the gearbox, plus Coulomb friction."""
    return (wheel_load_n_m + rolling_n_m * math.tanh(speed_rad_s / smoothing_rad_s)) * wheel_to_motor + coulomb_n_m * math.tanh(speed_rad_s)


def drive_command_v(command_v: float, resolution_v: float, supply_v: float) -> float:
    """A voltage command as the drive takes it: whole steps of the frame's resolution, clamped to the supply."""
    if not math.isfinite(command_v):
        raise SprayHilError(f"drive voltage command must be finite, got {command_v!r}")
    return command_quantized(command_v, resolution_v, supply_v)


def command_quantized(command_v: float, resolution_v: float, supply_v: float) -> float:
    """:func:`drive_command_v` of a finite command, on plain floats (the compiled offline loop calls it)."""
    # the command frame carries whole steps (1 mV); the same rounding as the codec
    u = round(command_v / resolution_v) * resolution_v if resolution_v > 0 else command_v
    return min(max(u, -supply_v), supply_v)


def drive_train_matrices(
    cfg: Config, motors: tuple[MotorConfig, MotorConfig], liquid_l: float | None, sloshing: bool
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Continuous A (6×6), B (6×4) of x = [θL, θR, ωL, ωR, iL, iR] with inputs [uL, uR, τL, τR]."""
    m_inv = np.linalg.inv(motor_inertia_matrix(cfg, liquid_l, sloshing))
    ml, mr = motors
    kt = np.diag([ml.torque_constant_n_m_per_a, mr.torque_constant_n_m_per_a])
    ke = np.diag([ml.back_emf_v_s_per_rad, mr.back_emf_v_s_per_rad])
    ra = np.diag([ml.resistance_ohm, mr.resistance_ohm])
    la_inv = np.diag([1.0 / ml.inductance_h, 1.0 / mr.inductance_h])
    bv = np.diag([ml.viscous_damping_n_m_s_per_rad, mr.viscous_damping_n_m_s_per_rad])
    a = np.zeros((6, 6))
    a[0:2, 2:4] = np.eye(2)
    a[2:4, 2:4] = -m_inv @ bv
    a[2:4, 4:6] = m_inv @ kt
    a[4:6, 2:4] = -la_inv @ ke
    a[4:6, 4:6] = -la_inv @ ra
    b = np.zeros((6, 4))
    b[4:6, 0:2] = la_inv  # voltages
    b[2:4, 2:4] = -m_inv  # load torques at the motor shafts
    return a, b


def rolling_resistance_n_m(cfg: Config, liquid_l: float) -> float:
    """Rolling resistance at one wheel axle (half the robot's weight on each wheel)."""
    tank = cfg.robot.tank
    mass = cfg.robot.body_mass_kg + liquid_l * (tank.liquid_density_kg_per_l if tank else 0.0)
    return cfg.robot.rolling_resistance_coeff * mass * cfg.robot.gravity_m_s2 / 2.0 * cfg.robot.wheel_radius_m


def _advance(x: Any, aux: Any, par: Any, soil: Any, white: Any, first: int, stop: int) -> int:
    """Physics steps ``first``..``stop``−1 of one control period, in place on ``x`` and ``aux``.

    The commanded voltages (after the supply clamp) are in ``aux``; ``soil``
    holds the modes of the rough-soil field, ``white`` the white-noise block
    ``aux[_WHITE_BLOCK]``. Returns the index of the next step: ``stop``, or
    earlier when the caller must first recompute Φ, Γ (the liquid has moved far
    enough from the discretization point) or load the next white-noise block.
    The arguments are lists (pure Python) or float64 arrays (compiled); the code
    reads the same either way.
    """
    f20, f21, f22, f23, f24, f25, f26, f27 = par[0], par[1], par[2], par[3], par[4], par[5], par[6], par[7]
    f30, f31, f32, f33, f34, f35, f36, f37 = par[8], par[9], par[10], par[11], par[12], par[13], par[14], par[15]
    f40, f41, f42, f43, f44, f45, f46, f47 = par[16], par[17], par[18], par[19], par[20], par[21], par[22], par[23]
    f50, f51, f52, f53, f54, f55, f56, f57 = par[24], par[25], par[26], par[27], par[28], par[29], par[30], par[31]
    f00, f01, f02, f03, f04, f05, f06, f07 = par[32], par[33], par[34], par[35], par[36], par[37], par[38], par[39]
    f10, f11, f12, f13, f14, f15, f16, f17 = par[40], par[41], par[42], par[43], par[44], par[45], par[46], par[47]
    rolling, ke_l, ke_r, head_l, head_r = par[_ROLLING], par[_KE_L], par[_KE_R], par[_HEAD_L], par[_HEAD_R]
    s0, coulomb, w2m, r, b, n, nb, dt = par[_S0], par[_COULOMB], par[_W2M], par[_R], par[_B], par[_N], par[_NB], par[_DT]
    has_tank, slosh, drain = par[_HAS_TANK] != 0.0, par[_SLOSH] != 0.0, par[_DRAIN] != 0.0
    density, fraction, omega, two_zeta, offset = par[_DENSITY], par[_FRACTION], par[_OMEGA], par[_TWO_ZETA], par[_OFFSET]
    drained, neg_w2, two_zw, soil_amp, discretized = par[_DRAINED], par[_NEG_W2], par[_TWO_ZW], par[_SOIL_AMP], par[_DISCRETIZED_L]
    white_std, white_period, constant, sine_amp, sine_w = par[_WHITE_STD], par[_WHITE_PERIOD], par[_CONSTANT], par[_SINE_AMP], par[_SINE_W]
    block = aux[_WHITE_BLOCK]
    x0, x1, x2, x3, x4, x5 = x[0], x[1], x[2], x[3], x[4], x[5]
    px, py, pth, trl, trr, t = aux[_PX], aux[_PY], aux[_PTH], aux[_TRAVEL_L], aux[_TRAVEL_R], aux[_TIME]
    v_prev, liq, zl, zlr, za, zar = aux[_V_PREV], aux[_LIQUID], aux[_LONG], aux[_LONG_RATE], aux[_LAT], aux[_LAT_RATE]
    ul, ur, command_l_v, command_r_v = aux[_UL], aux[_UR], aux[_CMD_L], aux[_CMD_R]
    j = first
    while j < stop:
        if has_tank and abs(liq - discretized) > _REDISCRETIZE_LITRES:
            break
        ul = power_stage_v(command_l_v, ke_l, x2, head_l)
        ur = power_stage_v(command_r_v, ke_r, x3, head_r)
        wl = wr = 0.0
        if white_std != 0.0:
            blk, row = white_slot(t, white_period)
            if blk != block:
                break
            wl = white_std * white[2 * row]
            wr = white_std * white[2 * row + 1]
        tl, tr = time_torques(t, wl, wr, constant, sine_amp, sine_w)
        if soil_amp != 0.0:
            tl += soil_amp * soil_sum(soil, 0, trl)
            tr += soil_amp * soil_sum(soil, 2 * SOIL_MODES, trr)
        if has_tank:
            f_long, yaw = slosh_loads(liq * density * fraction if slosh else 0.0, omega, two_zeta, zl, zlr, za, zar, offset)
            # virtual work: F·δs + M·δθ → wheel torques F·r/2 ∓ M·r/(2b); they DRIVE, so subtract
            tl = tl - (0.5 * f_long * r - 0.5 * yaw * r / b)
            tr = tr - (0.5 * f_long * r + 0.5 * yaw * r / b)
        tl = shaft_load_n_m(tl, rolling, x2, s0, w2m, coulomb)
        tr = shaft_load_n_m(tr, rolling, x3, s0, w2m, coulomb)
        d0 = f00 * x2 + f01 * x3 + f02 * x4 + f03 * x5 + f04 * ul + f05 * ur + f06 * tl + f07 * tr
        d1 = f10 * x2 + f11 * x3 + f12 * x4 + f13 * x5 + f14 * ul + f15 * ur + f16 * tl + f17 * tr
        n2 = f20 * x2 + f21 * x3 + f22 * x4 + f23 * x5 + f24 * ul + f25 * ur + f26 * tl + f27 * tr
        n3 = f30 * x2 + f31 * x3 + f32 * x4 + f33 * x5 + f34 * ul + f35 * ur + f36 * tl + f37 * tr
        n4 = f40 * x2 + f41 * x3 + f42 * x4 + f43 * x5 + f44 * ul + f45 * ur + f46 * tl + f47 * tr
        x5 = f50 * x2 + f51 * x3 + f52 * x4 + f53 * x5 + f54 * ul + f55 * ur + f56 * tl + f57 * tr
        x0 += d0
        x1 += d1
        x2, x3, x4 = n2, n3, n4
        dl = d0 / n
        dr = d1 / n
        trl += dl * r
        trr += dr * r
        px, py, pth = odometry_increment(px, py, pth, dl, dr, r, b)
        t += dt
        if has_tank:
            v = 0.5 * r * (x2 + x3) / n
            w = 0.5 * r * (x3 - x2) / nb
            a_long = (v - v_prev) / dt
            v_prev = v
            liq, zl, zlr, za, zar = tank_step(
                liq, zl, zlr, za, zar, a_long, v * w, abs(v) > _SPRAYING_SPEED_M_S, slosh, drain, drained, neg_w2, two_zw, dt
            )
        j += 1
    x[0], x[1], x[2], x[3], x[4], x[5] = x0, x1, x2, x3, x4, x5
    aux[_PX], aux[_PY], aux[_PTH], aux[_TRAVEL_L], aux[_TRAVEL_R], aux[_TIME] = px, py, pth, trl, trr, t
    aux[_V_PREV], aux[_LIQUID], aux[_LONG], aux[_LONG_RATE], aux[_LAT], aux[_LAT_RATE] = v_prev, liq, zl, zlr, za, zar
    aux[_UL], aux[_UR] = ul, ur
    return j


_HELPERS = (
    power_stage_v, shaft_load_n_m, soil_sum, time_torques, white_slot, odometry_increment, sinc, slosh_loads, tank_step,
)


def _fingerprint(funcs: tuple[Callable[..., Any], ...]) -> str:
    """Hash of the code (and module constants) of the functions the compiled loop inlines.

    numba's on-disk cache notices edits to this file only; the helpers live in
    other modules, so their fingerprint goes into the cached function's name.
    """
    h = hashlib.sha256()

    def add_code(code: types.CodeType) -> None:
        h.update(code.co_code)
        h.update(repr(code.co_names).encode())
        for const in code.co_consts:
            if isinstance(const, types.CodeType):
                add_code(const)
            else:
                h.update(repr(const).encode())

    for f in funcs:
        add_code(f.__code__)
        for name in f.__code__.co_names:
            value = f.__globals__.get(name)
            if isinstance(value, (int, float, str)):
                h.update(f"{name}={value!r}".encode())
    return h.hexdigest()[:16]


def _compile_advance() -> Callable[..., int] | None:
    """numba build of :func:`_advance` (same source and bits), or None without numba."""
    try:
        import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]
        from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]
    except ImportError:
        return None
    for helper in _HELPERS:
        register_jitable(helper)  # inlined when called from compiled code, plain Python otherwise
    kernel = types.FunctionType(_advance.__code__, _advance.__globals__, _advance.__name__)
    kernel.__qualname__ = f"_advance_{_fingerprint((_advance, *_HELPERS))}"
    vec = numba.float64[::1]
    # an explicit signature compiles now (or loads the cache), not in the middle of the first period
    signature = numba.int64(vec, vec, vec, vec, vec, numba.int64, numba.int64)
    compiled: Callable[..., int] = numba.njit(signature, cache=True, fastmath=False, error_model="python")(kernel)
    return compiled


@functools.cache
def compiled_advance() -> Callable[..., int] | None:
    """The compiled inner loop (built once per process), or None when numba is not installed."""
    return _compile_advance()


def jit_available() -> bool:
    """Whether numba is installed (builds the compiled loop on first call)."""
    return compiled_advance() is not None


class RobotPlant:
    """Discrete-time plant with explicit step ``dt_s`` (python-control style update).

    ``jit``: compile the inner loop with numba (None: when numba is installed).
    Both ways give bit-identical results. ``motors``: (left, right) drive constants in place
    of the config's motor and ``motor_mismatch``.
    """

    def __init__(
        self, cfg: Config, disturbance: DisturbanceConfig, initial_pose: Pose, dt_s: float, seed: int | None = None,
        jit: bool | None = None, motors: tuple[MotorConfig, MotorConfig] | None = None,
    ) -> None:
        self._cfg = cfg
        self._dist_cfg = disturbance
        self._dt = dt_s / cfg.physics.substeps
        self._substeps = cfg.physics.substeps
        # ``motors``: each drive's own constants (the Monte-Carlo study draws them); else the
        # config's motor on the left and its mismatched copy on the right
        self._motors = motors if motors is not None else (cfg.motor, mismatched_motor(cfg.motor, disturbance.motor_mismatch))
        self._dist = Disturbances(disturbance, cfg.seed if seed is None else seed)
        self._tank_cfg = cfg.robot.tank
        self._slosh = disturbance.slosh and self._tank_cfg is not None
        self._drain = disturbance.drain and self._tank_cfg is not None
        self._vmax = cfg.drive.supply_voltage_v
        self._resolution_v = cfg.drive.command_resolution_v
        self._counts_per_rad = cfg.drive.encoder_counts_per_rev / (2.0 * math.pi)
        advance = compiled_advance() if jit is None or jit else None
        if jit and advance is None:
            raise ConfigError("RobotPlant(jit=True): numba is not installed (pip install numba, or pass jit=None/False)")
        self._advance: Callable[..., int] = advance if advance is not None else _advance
        self.jit = advance is not None
        # compiled code takes float64 arrays; pure Python is fastest on lists
        self._store: Callable[[list[float]], Any] = (lambda v: np.array(v, np.float64)) if self.jit else list
        self.x = np.zeros(6)
        self._par: list[float] = [0.0] * _N_PAR
        self._set_constants()
        aux = [0.0] * _N_AUX
        aux[_PX], aux[_PY], aux[_PTH] = initial_pose.x_m, initial_pose.y_m, initial_pose.theta_rad
        if self._tank_cfg is not None:
            aux[_LIQUID] = self._tank_cfg.initial_l
        aux[_WHITE_BLOCK] = -1.0  # none loaded yet
        self._aux: Any = self._store(aux)
        self._pose: Pose | None = initial_pose
        self._white: Any = self._store([0.0] * 2)
        self._white_next: tuple[int, Any] | None = None  # (block, its numbers) drawn ahead by prefetch()
        self._soil: Any = self._store(list(self._dist.soil_modes))
        # (liquid discretized now, liquid of the next re-discretization, its parameters as list and as stored)
        self._discretized_next: tuple[float, float, list[float], Any] | None = None
        self._par_k: Any = None
        self._rediscretize()

    # ------------------------------------------------------------ model parts

    @property
    def motors(self) -> tuple[MotorConfig, MotorConfig]:
        """Each drive's own motor constants (left, right), as the physics uses them."""
        return self._motors

    def _set_constants(self) -> None:
        cfg, p, n = self._cfg, self._par, self._cfg.drive.gear_ratio
        k = DriveConstants.of(cfg, self._motors)
        (p[_KE_L], p[_KE_R]), (p[_HEAD_L], p[_HEAD_R]) = k.back_emf_v_s_per_rad, k.headroom_v
        p[_S0], p[_COULOMB], p[_W2M] = k.smoothing_rad_s, k.coulomb_n_m, k.wheel_to_motor
        p[_R], p[_B], p[_N] = cfg.robot.wheel_radius_m, cfg.robot.half_track_m, n
        p[_NB] = n * cfg.robot.half_track_m
        p[_DT] = self._dt
        d = self._dist
        p[_SOIL_AMP], p[_WHITE_STD], p[_WHITE_PERIOD] = d.soil_amp_n_m, d.white_std_n_m, d.white_period_s
        p[_CONSTANT], p[_SINE_AMP], p[_SINE_W] = d.constant_n_m, d.sine_amp_n_m, d.sine_w_rad_s
        tank = self._tank_cfg
        if tank is not None:
            sl = SloshCoefficients.of(tank)
            p[_HAS_TANK], p[_SLOSH], p[_DRAIN] = 1.0, float(self._slosh), float(self._drain)
            p[_DENSITY], p[_FRACTION], p[_OFFSET] = tank.liquid_density_kg_per_l, tank.slosh_mass_fraction, tank.tank_offset_m
            p[_OMEGA], p[_TWO_ZETA], p[_NEG_W2], p[_TWO_ZW] = sl.omega_rad_s, sl.two_zeta, sl.neg_omega2, sl.two_zeta_omega
            p[_DRAINED] = drained_per_step_l(tank, self._dt)

    def _rediscretize(self) -> None:
        """Exact ZOH of the linear drive train for the current liquid mass."""
        liquid = float(self._aux[_LIQUID])
        ahead = self._discretized_next
        self._discretized_next = None
        if ahead is not None and ahead[0] == self._par[_DISCRETIZED_L] and ahead[1] == liquid:
            self._par, self._par_k = ahead[2], ahead[3]  # prepared by prefetch() for exactly this liquid
            return
        self._par = self._discretization(liquid)
        self._par_k = self._store(self._par)

    def _discretization(self, liquid: float) -> list[float]:
        """The inner loop's parameters with Φ, Γ and the rolling resistance for ``liquid`` litres."""
        a, b = drive_train_matrices(self._cfg, self._motors, liquid if self._tank_cfg else None, self._slosh)
        aug = np.zeros((10, 10))
        aug[:6, :6] = a * self._dt
        aug[:6, 6:] = b * self._dt
        e = scipy.linalg.expm(aug)
        # the angles feed nothing back: Φ's first two columns are unit vectors, the update adds increments
        if not np.array_equal(e[:6, :2], np.eye(6)[:, :2]):
            raise SprayHilError("RobotPlant: the drive-train model has angle feedback; the inner loop assumes none")
        # rows ωL, ωR, iL, iR, then θL, θR (as increments); columns [ωL, ωR, iL, iR | uL, uR, τL, τR]
        block = e[[2, 3, 4, 5, 0, 1], 2:10]
        p = list(self._par)
        p[_PHI:_PHI + 48] = block.ravel().tolist()
        p[_DISCRETIZED_L] = liquid
        p[_ROLLING] = rolling_resistance_n_m(self._cfg, liquid)
        return p

    # ------------------------------------------------------------------- step

    def step(self, voltage_left_v: float, voltage_right_v: float) -> None:
        """Advance one control period with the two commanded voltages held."""
        aux = self._aux
        aux[_CMD_L] = drive_command_v(voltage_left_v, self._resolution_v, self._vmax)
        aux[_CMD_R] = drive_command_v(voltage_right_v, self._resolution_v, self._vmax)
        x = np.ascontiguousarray(self.x, np.float64) if self.jit else self.x.tolist()
        n, j = self._substeps, 0
        while True:
            j = self._advance(x, aux, self._par_k, self._soil, self._white, j, n)
            if j >= n:
                break
            self.refresh()
        self.x = x if self.jit else np.array(x)
        self._pose = None

    def save(self) -> PlantState:
        """The state now, to go back to with :meth:`restore` (a real-time drive undoing a free-run period).

        The inner loop advances ``x`` and ``aux`` in place; everything else is replaced, never
        mutated, so it is kept by reference.
        """
        return PlantState(self.x.copy(), self._aux.copy(), self._white, self._white_next, self._par, self._par_k,
                          self._discretized_next)

    def restore(self, state: PlantState) -> None:
        """Back to ``state`` (from :meth:`save`): the steps since are undone, bit for bit."""
        self.x, self._aux = state.x.copy(), state.aux.copy()
        self._white, self._white_next, self._par = state.white, state.white_next, state.par
        self._par_k, self._discretized_next = state.par_k, state.discretized_next
        self._pose = None

    def refresh(self) -> None:
        """What :func:`_advance` stopped for: a new Φ, Γ for the liquid now in the tank, or the next noise block."""
        aux = self._aux
        if self._tank_cfg is not None and abs(float(aux[_LIQUID]) - self._par[_DISCRETIZED_L]) > _REDISCRETIZE_LITRES:
            self._rediscretize()
        else:
            block = white_slot(float(aux[_TIME]), self._dist.white_period_s)[0]
            ahead = self._white_next
            self._white = ahead[1] if ahead is not None and ahead[0] == block else self._store(self._dist.white_block(block))
            self._white_next = None
            aux[_WHITE_BLOCK] = block

    def prefetch(self) -> None:
        """Draw the next white-noise block now, so that :meth:`refresh` only swaps it in.

        The same numbers as drawn at the refresh (a pure function of seed and block): a real-time
        drive calls it between SYNCs, where the draw (tenths of a millisecond, milliseconds in a
        process woken once a period) does not delay an answer. Cheap when already done.
        """
        nxt = int(self._aux[_WHITE_BLOCK]) + 1
        if nxt >= 1 and (self._white_next is None or self._white_next[0] != nxt):
            self._white_next = (nxt, self._store(self._dist.draw_white_block(nxt)))
        self._prefetch_discretization()

    def _prefetch_discretization(self) -> None:
        """Near the next re-discretization: compute it now for the liquid it will be made at.

        The inner loop stops for one when the tank has drained 0.25 L since the last, and the
        only thing that drains it is ``max(0, L − drained)`` once per spraying substep: walking
        that subtraction from the liquid now gives, bit for bit, the liquid it will stop at,
        whenever the spraying happens. Done only within ``_PREDICT_STEPS`` substeps of it (a
        walk of at most that many subtractions); :meth:`_rediscretize` takes the result only if
        the liquid is exactly the predicted one, so a wrong prediction costs the time it took.
        """
        if self._tank_cfg is None or not self._drain:
            return
        par = self._par
        disc, drained = par[_DISCRETIZED_L], par[_DRAINED]
        ahead = self._discretized_next
        if ahead is not None and ahead[0] == disc:
            return  # already prepared for this band
        liquid = float(self._aux[_LIQUID])
        if drained <= 0.0 or liquid - (disc - _REDISCRETIZE_LITRES) > _PREDICT_STEPS * drained:
            return
        for _ in range(_PREDICT_STEPS + 2):
            if abs(liquid - disc) > _REDISCRETIZE_LITRES:
                p = self._discretization(liquid)
                self._discretized_next = (disc, liquid, p, self._store(p))
                return
            if liquid == 0.0:
                return  # empty before the band's end: no re-discretization comes
            liquid = max(0.0, liquid - drained)

    def kernel_state(self) -> tuple[Any, Any]:
        """(x, aux) as the inner loop takes them (float64 arrays compiled, lists in pure Python).

        The offline loop (spray_hil/offline_kernel.py) advances them in place, calls
        :meth:`refresh` where :meth:`step` would (then :meth:`kernel_tables` again) and
        hands x back through :meth:`kernel_done`.
        """
        return (np.ascontiguousarray(self.x, np.float64) if self.jit else self.x.tolist()), self._aux

    def kernel_tables(self) -> tuple[Any, Any, Any]:
        """(par, soil, white) of the inner loop; valid until the next :meth:`refresh`."""
        return self._par_k, self._soil, self._white

    def kernel_done(self, x: Any) -> None:
        """The state of :meth:`kernel_state` was advanced outside :meth:`step`."""
        self.x = x if self.jit else np.array(x)
        self._pose = None

    @property
    def substeps(self) -> int:
        return self._substeps

    @property
    def command_limits(self) -> tuple[float, float, float]:
        """(command resolution [V], supply [V], encoder counts per motor radian)."""
        return self._resolution_v, self._vmax, self._counts_per_rad

    # ---------------------------------------------------------------- outputs

    @property
    def pose(self) -> Pose:
        if self._pose is None:
            a = self._aux
            self._pose = Pose(float(a[_PX]), float(a[_PY]), float(a[_PTH]))
        return self._pose

    @property
    def t_s(self) -> float:
        return float(self._aux[_TIME])

    def encoder_counts(self) -> tuple[int, int]:
        """Motor-shaft encoder counts (unbounded integers; the drive wraps them)."""
        k = self._counts_per_rad
        return math.floor(float(self.x[0]) * k), math.floor(float(self.x[1]) * k)

    def currents_a(self) -> tuple[float, float]:
        return float(self.x[4]), float(self.x[5])

    @property
    def liquid_l(self) -> float:
        return float(self._aux[_LIQUID]) if self._tank_cfg is not None else 0.0

    def snapshot(self) -> PlantSnapshot:
        a = self._aux
        return PlantSnapshot(
            self.t_s, self.pose, (float(self.x[0]), float(self.x[1])), (float(self.x[2]), float(self.x[3])),
            self.currents_a(), (float(a[_UL]), float(a[_UR])), self.liquid_l,
        )
