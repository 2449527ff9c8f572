"""The physical robot: two drives, gearboxes, body, tank and soil — one implementation.

Both the offline simulator and the virtual drive endpoint step this class, so the
physics exists once (design notes §1). State of the drive train (motor side)::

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
:func:`spray_hil.kinematics.odometry_step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from spray_hil.config import Config, DisturbanceConfig, MotorConfig
from spray_hil.disturbances import Disturbances
from spray_hil.kinematics import Pose, odometry_step
from spray_hil.motor import motor_inertia_matrix
from spray_hil.tank import TankState, tank_loads, tank_update

_SPRAYING_SPEED_M_S = 0.05
_REDISCRETIZE_LITRES = 0.25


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


class RobotPlant:
    """Discrete-time plant with explicit step ``dt_s`` (python-control style update)."""

    def __init__(
        self, cfg: Config, disturbance: DisturbanceConfig, initial_pose: Pose, dt_s: float, seed: int | None = None
    ) -> None:
        self._cfg = cfg
        self._dist_cfg = disturbance
        self._dt = dt_s / cfg.physics.substeps
        self._substeps = cfg.physics.substeps
        self._motors = (cfg.motor, mismatched_motor(cfg.motor, disturbance.motor_mismatch))
        self._dist = Disturbances(disturbance, cfg.seed if seed is None else seed)
        self._tank_cfg = cfg.robot.tank
        self._tank = TankState(self._tank_cfg.initial_l) if self._tank_cfg is not None else TankState(0.0)
        self._slosh = disturbance.slosh and self._tank_cfg is not None
        self._drain = disturbance.drain and self._tank_cfg is not None
        self.x = np.zeros(6)
        self.pose = initial_pose
        self.t_s = 0.0
        self._travel = [0.0, 0.0]
        self._applied = (0.0, 0.0)
        self._v_prev = 0.0
        self._discretized_litres = math.nan
        self._phi = np.eye(6)
        self._gamma = np.zeros((6, 4))
        self._rediscretize()
        n = cfg.drive.gear_ratio
        self._wheel_to_motor = 1.0 / (n * cfg.drive.gear_efficiency)
        self._rolling_n_m = 0.0
        self._counts_per_rad = cfg.drive.encoder_counts_per_rev / (2.0 * math.pi)

    # ------------------------------------------------------------ model parts

    def _rediscretize(self) -> None:
        """Exact ZOH of the linear drive train for the current liquid mass."""
        m = motor_inertia_matrix(self._cfg, self._tank.liquid_l if self._tank_cfg else None, self._slosh)
        m_inv = np.linalg.inv(m)
        ml, mr = self._motors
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
        aug = np.zeros((10, 10))
        aug[:6, :6] = a * self._dt
        aug[:6, 6:] = b * self._dt
        e = scipy.linalg.expm(aug)
        self._phi, self._gamma = e[:6, :6].copy(), e[:6, 6:].copy()
        self._discretized_litres = self._tank.liquid_l
        mass = self._cfg.robot.body_mass_kg + self._tank.liquid_l * (
            self._tank_cfg.liquid_density_kg_per_l if self._tank_cfg else 0.0
        )
        self._rolling_n_m = (
            self._cfg.robot.rolling_resistance_coeff * mass * self._cfg.robot.gravity_m_s2 / 2.0 * self._cfg.robot.wheel_radius_m
        )

    def _load_torques(self) -> tuple[float, float]:
        """Load torques at the motor shafts (positive opposes positive motion)."""
        cfg = self._cfg
        n = cfg.drive.gear_ratio
        r, b = cfg.robot.wheel_radius_m, cfg.robot.half_track_m
        dl, dr = self._dist.wheel_torques_n_m(self.t_s, self._travel[0], self._travel[1])
        f_long, yaw = tank_loads(self._tank, self._tank_cfg, self._slosh) if self._tank_cfg else (0.0, 0.0)
        # virtual work: F·δs + M·δθ → wheel torques F·r/2 ∓ M·r/(2b); they DRIVE, so subtract
        tl = dl - (0.5 * f_long * r - 0.5 * yaw * r / b)
        tr = dr - (0.5 * f_long * r + 0.5 * yaw * r / b)
        s0 = cfg.robot.rolling_speed_smoothing_rad_s * n
        coulomb = cfg.motor.coulomb_friction_n_m
        wl, wr = float(self.x[2]), float(self.x[3])
        tl = (tl + self._rolling_n_m * math.tanh(wl / s0)) * self._wheel_to_motor + coulomb * math.tanh(wl / 1.0)
        tr = (tr + self._rolling_n_m * math.tanh(wr / s0)) * self._wheel_to_motor + coulomb * math.tanh(wr / 1.0)
        return tl, tr

    def _drive_voltage(self, command_v: float, wheel: int) -> float:
        """What the drive's power stage applies: supply clamp, then the current limit."""
        motor = self._motors[wheel]
        vmax = self._cfg.drive.supply_voltage_v
        res = self._cfg.drive.command_resolution_v
        # the command frame carries whole steps (1 mV); the same rounding as the codec
        u = round(command_v / res) * res if res > 0 else command_v
        u = min(max(u, -vmax), vmax)
        emf = motor.back_emf_v_s_per_rad * float(self.x[2 + wheel])
        headroom = motor.resistance_ohm * self._cfg.drive.current_limit_a
        return min(max(u, emf - headroom), emf + headroom)

    # ------------------------------------------------------------------- step

    def step(self, voltage_left_v: float, voltage_right_v: float) -> None:
        """Advance one control period with the two commanded voltages held."""
        cfg = self._cfg
        r, b = cfg.robot.wheel_radius_m, cfg.robot.half_track_m
        n = cfg.drive.gear_ratio
        for _ in range(self._substeps):
            if self._tank_cfg is not None and abs(self._tank.liquid_l - self._discretized_litres) > _REDISCRETIZE_LITRES:
                self._rediscretize()
            ul = self._drive_voltage(voltage_left_v, 0)
            ur = self._drive_voltage(voltage_right_v, 1)
            tl, tr = self._load_torques()
            before_l, before_r = float(self.x[0]), float(self.x[1])
            self.x = self._phi @ self.x + self._gamma @ np.array([ul, ur, tl, tr])
            dl = (float(self.x[0]) - before_l) / n
            dr = (float(self.x[1]) - before_r) / n
            self._travel[0] += dl * r
            self._travel[1] += dr * r
            self.pose = odometry_step(self.pose, dl, dr, r, b)
            self.t_s += self._dt
            if self._tank_cfg is not None:
                v = 0.5 * r * (float(self.x[2]) + float(self.x[3])) / n
                w = 0.5 * r * (float(self.x[3]) - float(self.x[2])) / (n * b)
                a_long = (v - self._v_prev) / self._dt
                self._v_prev = v
                self._tank = tank_update(
                    self._tank, a_long, v * w, abs(v) > _SPRAYING_SPEED_M_S,
                    self._tank_cfg, self._slosh, self._drain, self._dt,
                )
            self._applied = (ul, ur)

    # ---------------------------------------------------------------- outputs

    def encoder_counts(self) -> tuple[int, int]:
        """Motor-shaft encoder counts (unbounded integers; the drive wraps them)."""
        k = self._counts_per_rad
        return math.floor(float(self.x[0]) * k), math.floor(float(self.x[1]) * k)

    def currents_a(self) -> tuple[float, float]:
        return float(self.x[4]), float(self.x[5])

    @property
    def liquid_l(self) -> float:
        return self._tank.liquid_l

    def snapshot(self) -> PlantSnapshot:
        return PlantSnapshot(
            self.t_s, self.pose, (float(self.x[0]), float(self.x[1])), (float(self.x[2]), float(self.x[3])),
            self.currents_a(), self._applied, self._tank.liquid_l,
        )
