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

Speed. One control period is ``substeps`` physics steps of plain float arithmetic in
:func:`spray_hil.plant_kernel._advance`, compiled by numba when it is installed and then
bit-identical to the pure-Python path (that module says how).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from spray_hil.config import Config, DisturbanceConfig, MotorConfig
from spray_hil.disturbances import Disturbances, white_slot
from spray_hil.errors import ConfigError, SprayHilError
from spray_hil.kinematics import Pose
from spray_hil.motor import motor_inertia_matrix
from spray_hil.plant_kernel import (  # the layout of aux and par is the inner loop's
    _B, _CMD_L, _CMD_R, _CONSTANT, _COULOMB, _DENSITY, _DISCRETIZED_L, _DRAIN, _DRAINED, _DT, _FRACTION, _HAS_TANK,
    _HEAD_L, _HEAD_R, _KE_L, _KE_R, _LIQUID, _N, _NB, _NEG_W2, _N_AUX, _N_PAR, _OFFSET, _OMEGA, _PHI, _PTH, _PX,
    _PY, _R, _REDISCRETIZE_LITRES, _ROLLING, _S0, _SINE_AMP, _SINE_W, _SLOSH, _SOIL_AMP, _TIME, _TWO_ZETA, _TWO_ZW,
    _UL, _UR, _W2M, _WHITE_BLOCK, _WHITE_PERIOD, _WHITE_STD, _advance, compiled_advance,
)
from spray_hil.tank import SloshCoefficients, drained_per_step_l

_PREDICT_STEPS = 400  # physics substeps ahead a re-discretization is prepared by prefetch()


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


class PlantState(NamedTuple):
    """A copy of the plant's evolving state (:meth:`RobotPlant.save`), for :meth:`RobotPlant.restore`.

    A tuple, not a frozen dataclass: a real-time drive saves one before every free-run period
    (:class:`spray_hil.virtual_bus.serving.SyncClock`), and a frozen dataclass's ``__init__``
    costs as much as the two array copies in it.
    """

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
        self._substeps_of(x, 0, self._substeps)
        self.x = x if self.jit else np.array(x)
        self._pose = None

    def step_switching(self, before_left_v: float, before_right_v: float, voltage_left_v: float, voltage_right_v: float,
                       before_substeps: int) -> None:
        """One control period whose first ``before_substeps`` physics steps hold the ``before_`` voltages and
        the rest the new ones: the drives latched the new command that far into the period (a SYNC off
        the plant's grid, :attr:`~spray_hil.virtual_bus.serving.SyncClock.offset_ns`). 0: :meth:`step`."""
        n = self._substeps
        j = min(max(int(before_substeps), 0), n)
        if j == 0:
            self.step(voltage_left_v, voltage_right_v)
            return
        aux = self._aux
        aux[_CMD_L] = drive_command_v(before_left_v, self._resolution_v, self._vmax)
        aux[_CMD_R] = drive_command_v(before_right_v, self._resolution_v, self._vmax)
        x = np.ascontiguousarray(self.x, np.float64) if self.jit else self.x.tolist()
        self._substeps_of(x, 0, j)
        aux[_CMD_L] = drive_command_v(voltage_left_v, self._resolution_v, self._vmax)
        aux[_CMD_R] = drive_command_v(voltage_right_v, self._resolution_v, self._vmax)
        self._substeps_of(x, j, n)
        self.x = x if self.jit else np.array(x)
        self._pose = None

    def _substeps_of(self, x: Any, first: int, stop: int) -> None:
        """Physics steps ``first`` … ``stop``−1 of the period on ``x`` (the voltages in ``aux``), refreshing where the inner loop asks."""
        j = first
        while j < stop:
            j = self._advance(x, self._aux, self._par_k, self._soil, self._white, j, stop)
            if j < stop:
                self.refresh()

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

    def encoder_counts_at(self, ahead_s: float) -> tuple[int, int]:
        """The counts ``ahead_s`` after the plant's time, the shafts turning at their speeds now: a SYNC a
        fraction of a period off the plant's grid latches them there. The acceleration over that
        fraction is left out: ½·α·t² is under a count even at full acceleration over a whole
        500 Hz period (≈ 1 080 rad/s² from rest at 12 V: 0.7 counts)."""
        x, k = self.x, self._counts_per_rad
        return (math.floor((float(x[0]) + float(x[2]) * ahead_s) * k),
                math.floor((float(x[1]) + float(x[3]) * ahead_s) * k))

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
