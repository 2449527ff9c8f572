"""Drive model against the numbers of docs/design.md §2, and the plant against eq. 11."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from spray_hil.config import Config, DisturbanceConfig, load_config_file
from spray_hil.kinematics import Pose
from spray_hil.motor import coefficients, current_commanded_coefficients, drive_coefficients, motor_inertia_matrix, top_speed_m_s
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


def test_current_commanded_plant_is_the_mechanics_behind_a_first_order_current_loop() -> None:
    """(J/ωc)θ‴ + (J + B/ωc)θ″ + Bθ′ = Kt·i*: poles 0, −B/J and −ωc; as ωc → ∞, Jθ″ + Bθ′ = Kt·i."""
    m = Config().motor
    j, b, kt = 1.3e-4, m.viscous_damping_n_m_s_per_rad, m.torque_constant_n_m_per_a
    k = current_commanded_coefficients(m, 1000.0, j)
    wc = 2 * math.pi * 1000.0
    assert (k.a1, k.a2, k.a3, k.c) == pytest.approx((j / wc, j + b / wc, b, kt))
    assert np.allclose(np.sort(k.poles()), np.sort([0.0, -b / j, -wc]), rtol=1e-6)
    fast = current_commanded_coefficients(m, 1e9, j)
    assert fast.a1 == pytest.approx(0.0, abs=1e-12) and fast.a2 == pytest.approx(j) and fast.a3 == b


def test_the_controllers_current_model_predicts_the_plant_behind_the_cst_drive() -> None:
    """A current-target step through the CST drive front-end into the no-load paper plant (coaxial, no
    body): the motor's speed follows the controller's model within 5 %.

    Not exactly: the drive applies one mean voltage per period with the back EMF of the speed at the
    SYNC, so while the motor accelerates the rising back EMF costs it ~4 % of the current (the
    controller's observer takes that as an input disturbance; docs/cia402.md)."""
    from spray_hil.cia402 import CST_TRACK, cst_drive_of, cst_output_v, target_torque_per_mille
    from spray_hil.config import with_overrides
    from spray_hil.observer import discretize

    base = load_config_file(CONFIGS / "paper.yaml")
    cfg = with_overrides(base, {"drive": {"command": "current"}, "hil": {"loop": {"driver": "cia402"}}})
    drive = cst_drive_of(cfg)
    dt = drive.period_s
    plant = _no_load_plant(cfg, dt)
    k = drive_coefficients(cfg)
    phi, gamma = discretize(k, dt)
    raw = target_torque_per_mille(0.5, drive.rated_torque_n_m, drive.torque_constant_n_m_per_a, 32767)
    applied_a = raw / 1000.0 * drive.rated_torque_n_m / drive.torque_constant_n_m_per_a
    x = np.zeros(3)
    speeds, model = [], []
    for _ in range(200):
        u = cst_output_v(drive, CST_TRACK, raw, float(plant.x[4]), float(plant.x[2]))
        plant.step(u, u)
        x = phi @ x + gamma * applied_a
        speeds.append(float(plant.x[2]))
        model.append(float(x[1]))
    assert max(speeds) > 20.0  # the motor spun up
    assert np.max(np.abs(np.array(speeds) - np.array(model))) < 0.05 * max(speeds)
    assert abs(float(plant.x[4]) - applied_a) < 0.05 * applied_a  # the current sits near its target


@pytest.mark.parametrize("mismatch", [-0.2, 0.2])
def test_the_cst_drives_current_loop_regulates_a_mismatched_motors_current(mismatch: float) -> None:
    """Each drive's loop regulates the current of the motor it drives (Ra, Ke off by ±20 %): the current
    reaches its target on both sides; the mismatch is left to the torque constant."""
    from spray_hil.cia402 import CST_TRACK, cst_drive_of, cst_output_v, target_torque_per_mille
    from spray_hil.config import with_overrides

    base = load_config_file(CONFIGS / "paper.yaml")
    cfg = with_overrides(base, {"drive": {"command": "current"}, "hil": {"loop": {"driver": "cia402"}}})
    plant = RobotPlant(cfg, DisturbanceConfig(slosh=False, drain=False, motor_mismatch=mismatch), Pose(0, 0, 0),
                       cfg.controller.period_ns * 1e-9)
    drives = [cst_drive_of(cfg, None, m) for m in plant.motors]
    d = drives[0]
    raw = target_torque_per_mille(0.5, d.rated_torque_n_m, d.torque_constant_n_m_per_a, 32767)
    target_a = raw / 1000.0 * d.rated_torque_n_m / d.torque_constant_n_m_per_a
    for _ in range(100):
        plant.step(*(cst_output_v(drives[i], CST_TRACK, raw, float(plant.x[4 + i]), float(plant.x[2 + i])) for i in (0, 1)))
    for i in (0, 1):
        # within the few per cent the rising back EMF costs while accelerating (more for the stronger motor)
        assert abs(float(plant.x[4 + i]) - target_a) < 0.08 * target_a, i
    assert plant.motors[1].back_emf_v_s_per_rad != plant.motors[0].back_emf_v_s_per_rad
