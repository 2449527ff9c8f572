"""Drive model against the numbers of docs/design.md §2, and the plant against eq. 11."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from spray_hil.config import Config, DisturbanceConfig, load_config_file
from spray_hil.kinematics import Pose
from spray_hil.motor import coefficients, motor_inertia_matrix, top_speed_m_s
from spray_hil.plant import RobotPlant

from conftest_paths import CONFIGS


def test_eq17_coefficients_and_poles() -> None:
    cfg = Config()
    k = coefficients(cfg.motor)
    m = cfg.motor
    assert k.a1 == pytest.approx(m.inductance_h * m.rotor_inertia_kg_m2)
    assert k.a2 == pytest.approx(m.inductance_h * m.viscous_damping_n_m_s_per_rad + m.resistance_ohm * m.rotor_inertia_kg_m2)
    assert k.a3 == pytest.approx(m.resistance_ohm * m.viscous_damping_n_m_s_per_rad + m.torque_constant_n_m_per_a * m.back_emf_v_s_per_rad)
    poles = k.poles()
    assert poles[0] == 0.0
    assert poles[1] == pytest.approx(-44.3, abs=0.5)
    assert poles[2] == pytest.approx(-6236, abs=5)


def test_speed_per_volt_and_top_speed() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    k = coefficients(cfg.motor)
    assert k.no_load_speed_per_volt == pytest.approx(14.89, abs=0.01)
    assert 24 * k.no_load_speed_per_volt == pytest.approx(357, abs=1)
    assert 24 * k.no_load_speed_per_volt / 33 == pytest.approx(10.8, abs=0.05)
    assert top_speed_m_s(cfg) == pytest.approx(0.54, abs=0.005)


def test_reflected_inertia_divides_by_gear_ratio_squared() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    m = motor_inertia_matrix(cfg)
    body = m - cfg.motor.rotor_inertia_kg_m2 * np.eye(2)
    r = cfg.robot.wheel_radius_m
    mass = cfg.robot.body_mass_kg + 20.0
    # straight-line mode: both wheels together carry the whole mass
    assert (body[0, 0] + body[0, 1]) * 33**2 == pytest.approx(mass * r * r / 2 + cfg.robot.wheel_inertia_kg_m2, rel=1e-9)


def _no_load_plant(cfg: Config, dt: float) -> RobotPlant:
    return RobotPlant(cfg, DisturbanceConfig(slosh=False, drain=False), Pose(0, 0, 0), dt)


def test_plant_matches_eq11_transfer_function() -> None:
    """The paper config's plant is eq. 11 exactly: compare a voltage step with scipy.signal."""
    cfg = load_config_file(CONFIGS / "paper.yaml")
    dt = 1e-3
    plant = _no_load_plant(cfg, dt)
    m = cfg.motor
    num = [m.torque_constant_n_m_per_a]
    den = np.polyadd(
        np.polymul([1, 0], np.polymul([m.inductance_h, m.resistance_ohm], [m.rotor_inertia_kg_m2, m.viscous_damping_n_m_s_per_rad])),
        [m.torque_constant_n_m_per_a * m.back_emf_v_s_per_rad, 0],
    )
    t = np.arange(0, 0.3, dt)
    _, y, _ = scipy.signal.lsim((num, den), U=np.full(t.size, 2.0), T=t)
    angles = []
    for _ in t:
        angles.append(float(plant.x[0]))
        plant.step(2.0, 2.0)
    assert np.max(np.abs(np.array(angles) - y)) < 1e-6 * max(1.0, float(np.max(np.abs(y))))


def test_no_load_speed_at_24_v_geared() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"rolling_resistance_coeff": 0.0}), "motor": cfg.motor.model_copy(update={"coulomb_friction_n_m": 0.0})})
    plant = _no_load_plant(cfg, 1e-3)
    for _ in range(3000):
        plant.step(24.0, 24.0)
    # B is the only load left: speed = C/A3·V at the motor
    assert float(plant.x[2]) == pytest.approx(24 * coefficients(cfg.motor).no_load_speed_per_volt, rel=2e-3)


def test_current_limit_and_supply_clamp() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    plant = _no_load_plant(cfg, 1e-3)
    peak = 0.0
    for _ in range(200):
        plant.step(100.0, -100.0)  # garbage-large command: the power stage clamps it
        peak = max(peak, *map(abs, plant.currents_a()))
        assert all(abs(u) <= cfg.drive.supply_voltage_v for u in plant.snapshot().applied_voltage_v)
    assert peak <= cfg.drive.current_limit_a * 1.05


def test_encoder_quantization() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    plant = _no_load_plant(cfg, 1e-3)
    plant.x[0] = 2 * math.pi * 1.5 + 1e-9
    plant.x[1] = -1e-9
    assert plant.encoder_counts() == (3072, -1)
