"""Pesticide tank: liquid that drains while spraying and sloshes on start, stop and turns.

The sloshing share of the liquid is the classic equivalent mechanical model: a
mass m_s on a spring-damper tuned to the first slosh mode, one along the robot's
x axis and one along y. Driven by the body's acceleration a, the relative
displacement z obeys  m_s·(z̈ + a) = −k·z − c·ż,  and the tank pushes the body
with F = k·z + c·ż. The longitudinal force loads both wheels; the lateral force,
acting at the tank's offset from the axle, is a yaw moment. The rest of the
liquid moves with the body (its mass is in :func:`spray_hil.motor.body_inertia_matrix`).

The physics lives in two float-only functions, :func:`slosh_loads` and
:func:`tank_step`, so that the plant's inner loop (plain floats, optionally
compiled, see :mod:`spray_hil.plant_kernel`) and the :class:`TankState` API below run
the same arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spray_hil.config import TankConfig

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class TankState:
    liquid_l: float
    long_m: float = 0.0
    long_rate_m_s: float = 0.0
    lat_m: float = 0.0
    lat_rate_m_s: float = 0.0


@dataclass(frozen=True, slots=True)
class SloshCoefficients:
    """Constants of the slosh model, precomputed once (the float order matches the formulas)."""

    omega_rad_s: float  # 2π·f of the first slosh mode
    two_zeta: float  # 2ζ, for the damper c = 2ζ·m_s·ω
    neg_omega2: float  # −ω², spring term of the relative motion
    two_zeta_omega: float  # 2ζω, damper term of the relative motion

    @classmethod
    def of(cls, params: TankConfig) -> "SloshCoefficients":
        w = TWO_PI * params.slosh_frequency_hz
        z = params.slosh_damping_ratio
        return cls(w, 2.0 * z, -w * w, 2.0 * z * w)


def slosh_mass_kg(state: TankState, params: TankConfig, slosh: bool) -> float:
    return state.liquid_l * params.liquid_density_kg_per_l * params.slosh_mass_fraction if slosh else 0.0


def slosh_loads(
    mass_kg: float, omega_rad_s: float, two_zeta: float,
    long_m: float, long_rate_m_s: float, lat_m: float, lat_rate_m_s: float, offset_m: float,
) -> tuple[float, float]:
    """(longitudinal force on the body [N], yaw moment on the body [N·m]) of a sloshing mass."""
    if mass_kg == 0.0:
        return 0.0, 0.0
    k, c = mass_kg * omega_rad_s * omega_rad_s, two_zeta * mass_kg * omega_rad_s
    return k * long_m + c * long_rate_m_s, (k * lat_m + c * lat_rate_m_s) * offset_m


def tank_step(
    liquid_l: float, long_m: float, long_rate_m_s: float, lat_m: float, lat_rate_m_s: float,
    accel_long_m_s2: float, accel_lat_m_s2: float, spraying: bool, slosh: bool, drain: bool,
    drained_l: float, neg_omega2: float, two_zeta_omega: float, dt_s: float,
) -> tuple[float, float, float, float, float]:
    """Advance the tank by dt: semi-implicit Euler of both slosh modes, then drain.

    ``drained_l`` is the volume one step of spraying removes. Returns
    (liquid, long, long rate, lat, lat rate); an empty or non-sloshing tank is at rest.
    """
    liquid = liquid_l
    if drain and spraying:
        liquid = max(0.0, liquid - drained_l)
    if not slosh or liquid == 0.0:
        return liquid, 0.0, 0.0, 0.0, 0.0
    lr = long_rate_m_s + dt_s * (neg_omega2 * long_m - two_zeta_omega * long_rate_m_s - accel_long_m_s2)
    ar = lat_rate_m_s + dt_s * (neg_omega2 * lat_m - two_zeta_omega * lat_rate_m_s - accel_lat_m_s2)
    return liquid, long_m + dt_s * lr, lr, lat_m + dt_s * ar, ar


def drained_per_step_l(params: TankConfig, dt_s: float) -> float:
    return params.drain_l_per_min / 60.0 * dt_s


def tank_loads(state: TankState, params: TankConfig, slosh: bool) -> tuple[float, float]:
    """(longitudinal force on the body [N], yaw moment on the body [N·m])."""
    k = SloshCoefficients.of(params)
    return slosh_loads(
        slosh_mass_kg(state, params, slosh), k.omega_rad_s, k.two_zeta,
        state.long_m, state.long_rate_m_s, state.lat_m, state.lat_rate_m_s, params.tank_offset_m,
    )


def tank_update(
    state: TankState, accel_long_m_s2: float, accel_lat_m_s2: float, spraying: bool,
    params: TankConfig, slosh: bool, drain: bool, dt_s: float,
) -> TankState:
    """Advance the tank by dt: semi-implicit Euler of both slosh modes, then drain."""
    k = SloshCoefficients.of(params)
    return TankState(*tank_step(
        state.liquid_l, state.long_m, state.long_rate_m_s, state.lat_m, state.lat_rate_m_s,
        accel_long_m_s2, accel_lat_m_s2, spraying, slosh, drain,
        drained_per_step_l(params, dt_s), k.neg_omega2, k.two_zeta_omega, dt_s,
    ))
