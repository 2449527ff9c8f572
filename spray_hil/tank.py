"""Pesticide tank: liquid that drains while spraying and sloshes on start, stop and turns.

The sloshing share of the liquid is the classic equivalent mechanical model: a
mass m_s on a spring-damper tuned to the first slosh mode, one along the robot's
x axis and one along y. Driven by the body's acceleration a, the relative
displacement z obeys  m_s·(z̈ + a) = −k·z − c·ż,  and the tank pushes the body
with F = k·z + c·ż. The longitudinal force loads both wheels; the lateral force,
acting at the tank's offset from the axle, is a yaw moment. The rest of the
liquid moves with the body (its mass is in :func:`spray_hil.motor.body_inertia_matrix`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spray_hil.config import TankConfig


@dataclass(frozen=True, slots=True)
class TankState:
    liquid_l: float
    long_m: float = 0.0
    long_rate_m_s: float = 0.0
    lat_m: float = 0.0
    lat_rate_m_s: float = 0.0


def slosh_mass_kg(state: TankState, params: TankConfig, slosh: bool) -> float:
    return state.liquid_l * params.liquid_density_kg_per_l * params.slosh_mass_fraction if slosh else 0.0


def tank_loads(state: TankState, params: TankConfig, slosh: bool) -> tuple[float, float]:
    """(longitudinal force on the body [N], yaw moment on the body [N·m])."""
    ms = slosh_mass_kg(state, params, slosh)
    if ms == 0.0:
        return 0.0, 0.0
    w = 2.0 * math.pi * params.slosh_frequency_hz
    k, c = ms * w * w, 2.0 * params.slosh_damping_ratio * ms * w
    f_long = k * state.long_m + c * state.long_rate_m_s
    f_lat = k * state.lat_m + c * state.lat_rate_m_s
    return f_long, f_lat * params.tank_offset_m


def tank_update(
    state: TankState, accel_long_m_s2: float, accel_lat_m_s2: float, spraying: bool,
    params: TankConfig, slosh: bool, drain: bool, dt_s: float,
) -> TankState:
    """Advance the tank by dt: semi-implicit Euler of both slosh modes, then drain."""
    liquid = state.liquid_l
    if drain and spraying:
        liquid = max(0.0, liquid - params.drain_l_per_min / 60.0 * dt_s)
    if not slosh or liquid == 0.0:
        return TankState(liquid)
    w = 2.0 * math.pi * params.slosh_frequency_hz
    z = params.slosh_damping_ratio
    lr = state.long_rate_m_s + dt_s * (-w * w * state.long_m - 2.0 * z * w * state.long_rate_m_s - accel_long_m_s2)
    ar = state.lat_rate_m_s + dt_s * (-w * w * state.lat_m - 2.0 * z * w * state.lat_rate_m_s - accel_lat_m_s2)
    return TankState(liquid, state.long_m + dt_s * lr, lr, state.lat_m + dt_s * ar, ar)
