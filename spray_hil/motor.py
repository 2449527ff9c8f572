"""DC servo motor model (paper eqs. 11 and 17) with gearbox and reflected load.

The paper's third-order model of one drive, from voltage ``u`` to motor angle
``θ`` (eq. 11)::

    G(s) = Kt / ( s·(La·s + Ra)·(J·s + B) + Kt·Ke·s )
         = C / ( s·(A1·s² + A2·s + A3) )          (eq. 17)

    A1 = La·J,  A2 = La·B + Ra·J,  A3 = Ra·B + Kt·Ke,  C = Kt

Behind a drive that closes the current loop (``drive.command: current``, a CiA 402 drive in CST)
the controller commands the current target i* and the plant is the mechanics behind the loop
(:func:`current_commanded_coefficients`, docs/cia402.md "Control in the drive's units"):

    (J/ωc)·θ‴ + (J + B/ωc)·θ″ + B·θ′ = Kt·i*      (the loop a first-order lag to ωc)

the same structure as eq. 17 with other coefficients, so one set of sampled-data machinery
(observer, sliding surface, analysis) serves both drive types.

Design notes §3.4: the encoder sits on the motor shaft and the wheel turns 1/N
as fast (N = 33). The robot body's inertia reaches the motor divided by N²;
:func:`effective_inertia` adds it to J for the controller's per-wheel model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from spray_hil.cia402 import drive_current_limit_a
from spray_hil.config import Config, MotorConfig


@dataclass(frozen=True, slots=True)
class MotorCoefficients:
    """A1, A2, A3, C of eq. 17 (SI units)."""

    a1: float
    a2: float
    a3: float
    c: float

    @property
    def no_load_speed_per_volt(self) -> float:
        """Steady-state motor speed per volt, C/A3 [rad/s/V]."""
        return self.c / self.a3

    def poles(self) -> NDArray[np.float64]:
        """Poles of θ/U: 0 and the roots of A1·s² + A2·s + A3 (sorted, real parts)."""
        roots = np.roots([self.a1, self.a2, self.a3])
        return np.sort(np.concatenate([[0.0], roots.real]))[::-1]

    def state_matrices(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Eq. 17: x = [θ, θ', θ''], ẋ = A x + B u."""
        a = np.array(
            [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -self.a3 / self.a1, -self.a2 / self.a1]]
        )
        b = np.array([0.0, 0.0, self.c / self.a1])
        return a, b


def coefficients(motor: MotorConfig, inertia_kg_m2: float | None = None) -> MotorCoefficients:
    """Eq. 17 coefficients; ``inertia_kg_m2`` replaces J (e.g. with reflected load)."""
    j = motor.rotor_inertia_kg_m2 if inertia_kg_m2 is None else inertia_kg_m2
    la, ra, b = motor.inductance_h, motor.resistance_ohm, motor.viscous_damping_n_m_s_per_rad
    kt, ke = motor.torque_constant_n_m_per_a, motor.back_emf_v_s_per_rad
    return MotorCoefficients(a1=la * j, a2=la * b + ra * j, a3=ra * b + kt * ke, c=kt)


def current_commanded_coefficients(
    motor: MotorConfig, bandwidth_hz: float, inertia_kg_m2: float | None = None
) -> MotorCoefficients:
    """A1, A2, A3, C of the plant from current target i* (A) to motor angle behind a current loop.

    J·θ″ + B·θ′ = Kt·i with i = i*/(1 + s/ωc), ωc = 2π·``bandwidth_hz``, gives
    (J/ωc)·θ‴ + (J + B/ωc)·θ″ + B·θ′ = Kt·i*: A1 = J/ωc, A2 = J + B/ωc, A3 = B, C = Kt.
    The back-EMF term Kt·Ke/Ra of eq. 17 is gone: the current loop compensates it.
    """
    j = motor.rotor_inertia_kg_m2 if inertia_kg_m2 is None else inertia_kg_m2
    wc = 2.0 * math.pi * bandwidth_hz
    b = motor.viscous_damping_n_m_s_per_rad
    return MotorCoefficients(a1=j / wc, a2=j + b / wc, a3=b, c=motor.torque_constant_n_m_per_a)


def drive_coefficients(cfg: Config, motor: MotorConfig | None = None, inertia_kg_m2: float | None = None) -> MotorCoefficients:
    """The controller's per-wheel plant for what the drive is commanded in (``drive.command``)."""
    m = cfg.motor if motor is None else motor
    if cfg.drive.command == "current":
        return current_commanded_coefficients(m, cfg.hil.cia402.current_loop_bandwidth_hz, inertia_kg_m2)
    return coefficients(m, inertia_kg_m2)


def command_limit(cfg: Config) -> float:
    """The largest command the controller may send, in the drive's units (V, or A for ``current``).

    ``controller.voltage_margin`` is the share of the drive's range: of the supply for a voltage
    drive, of the current the drive allows (its current limit and max torque 0x6072) for a
    current-commanded one.
    """
    margin = cfg.controller.voltage_margin
    if cfg.drive.command == "current":
        return margin * drive_current_limit_a(cfg)
    return margin * cfg.drive.supply_voltage_v


def liquid_mass_kg(cfg: Config, liquid_l: float | None = None) -> float:
    tank = cfg.robot.tank
    if tank is None:
        return 0.0
    litres = tank.initial_l if liquid_l is None else liquid_l
    return litres * tank.liquid_density_kg_per_l


def body_inertia_matrix(
    cfg: Config, liquid_l: float | None = None, sloshing: bool = False
) -> NDArray[np.float64]:
    """Robot body inertia seen at the two WHEEL axles (kg·m²), left/right coupled.

    From the kinetic energy ½·m·v² + ½·I·ω² with v = r(φ̇L + φ̇R)/2 and
    ω = r(φ̇R − φ̇L)/(2b) (eq. 10 in REP 103 convention). With ``sloshing`` the
    sloshing share of the liquid is left out: :mod:`spray_hil.tank` models it.
    """
    r, b = cfg.robot.wheel_radius_m, cfg.robot.half_track_m
    tank = cfg.robot.tank
    liquid = liquid_mass_kg(cfg, liquid_l)
    if tank is not None and sloshing:
        liquid *= 1.0 - tank.slosh_mass_fraction
    m = cfg.robot.body_mass_kg + liquid
    iz = cfg.robot.body_yaw_inertia_kg_m2
    if tank is not None:
        # the liquid rides at the tank's offset from the axle (parallel-axis term)
        iz += liquid * tank.tank_offset_m**2
    trans = m * r * r / 4.0
    rot = iz * r * r / (4.0 * b * b)
    return np.array([[trans + rot, trans - rot], [trans - rot, trans + rot]])


def motor_inertia_matrix(
    cfg: Config, liquid_l: float | None = None, sloshing: bool = False
) -> NDArray[np.float64]:
    """Total inertia at the two MOTOR shafts: rotor + (wheel + body)/N² (docs/design.md §3.4)."""
    n = cfg.drive.gear_ratio
    wheel = cfg.robot.wheel_inertia_kg_m2 * np.eye(2)
    body = body_inertia_matrix(cfg, liquid_l, sloshing)
    return cfg.motor.rotor_inertia_kg_m2 * np.eye(2) + (wheel + body) / (n * n)


def effective_inertia(cfg: Config) -> float:
    """Per-wheel inertia for the controller's decoupled model (diagonal of the full tank matrix)."""
    return float(motor_inertia_matrix(cfg)[0, 0])


def top_speed_m_s(cfg: Config) -> float:
    """No-load robot speed at full supply: V·C/A3 at the motor, /N at the wheel, ·r."""
    k = coefficients(cfg.motor)
    return cfg.drive.supply_voltage_v * k.no_load_speed_per_volt / cfg.drive.gear_ratio * cfg.robot.wheel_radius_m
