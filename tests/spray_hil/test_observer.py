"""The observer recovers speed, acceleration and a constant load from quantized counts."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from spray_hil.config import Config, DisturbanceConfig, load_config_file
from spray_hil.controller import nominal_wheel_model
from spray_hil.kinematics import Pose
from spray_hil.observer import GAIN_HORIZON, WheelModel, WheelObserver, augmented, kalman_gains
from spray_hil.plant import RobotPlant

from conftest_paths import CONFIGS


@pytest.mark.parametrize("load_n_m", [0.0, 0.02, -0.05])
def test_observer_tracks_a_loaded_motor(load_n_m: float) -> None:
    cfg = load_config_file(CONFIGS / "paper.yaml")
    dist = DisturbanceConfig(slosh=False, drain=False, constant_load_n_m=load_n_m)
    plant = RobotPlant(cfg, dist, Pose(0, 0, 0), 1e-3)
    obs = WheelObserver(nominal_wheel_model(cfg), cfg.controller.observer)
    obs.reset(plant.encoder_counts()[0])
    u = 3.0
    estimates = []
    for k in range(2000):
        # the voltage acting over the last period is what the observer is told
        estimates.append(obs.update(plant.encoder_counts()[0], 0.0 if k == 0 else u))
        plant.step(u, u)
    late = estimates[-500:]
    true_speed = float(plant.x[2])
    assert np.mean([e.speed_rad_s for e in late]) == pytest.approx(true_speed, rel=2e-3)
    assert abs(np.mean([e.accel_rad_s2 for e in late])) < 5.0
    expected_d = -load_n_m * cfg.motor.resistance_ohm / cfg.motor.torque_constant_n_m_per_a
    assert np.mean([e.disturbance_v for e in late]) == pytest.approx(expected_d, abs=0.02)


def _gap_error_map(model: WheelModel, gain: NDArray[np.float64], gap: int) -> float:
    """Spectral radius of the estimate error's map over a gap: `gap` predictions, then a correction."""
    f, _ = augmented(model)
    h = np.array([[1.0, 0.0, 0.0, 0.0]])
    return float(np.max(np.abs(np.linalg.eigvals((np.eye(4) - np.outer(gain, h)) @ np.linalg.matrix_power(f, gap + 1)))))


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_the_gain_after_a_gap_keeps_the_estimate_error_contracting(rate_hz: float) -> None:
    """A measurement after coasted periods is corrected with its gap's gain: over gaps of up to 8
    7 periods the error map contracts; the every-period gain would amplify it from gaps of 3–4 on.
    (From 8 coasted periods at 500 Hz, 16 at 1 kHz, one map's radius passes 1: a gap that long
    repeated back to back, which the loop's stall and missed-feedback limits stop.)"""
    cfg = load_config_file(CONFIGS / "asr.yaml")
    model = nominal_wheel_model(cfg, 1.0 / rate_hz)
    gains = kalman_gains(model, cfg.controller.observer)
    assert gains.shape == (GAIN_HORIZON, 4)
    for gap in range(8):
        assert _gap_error_map(model, gains[gap], gap) < 1.0, gap
    assert max(_gap_error_map(model, gains[0], gap) for gap in range(8)) > 1.0  # the old fixed gain
    # a longer gap trusts the prediction less: the position's gain grows toward 1
    assert all(np.diff(gains[:, 0]) >= 0.0) and gains[-1, 0] == pytest.approx(1.0, abs=1e-3)


def _track_with_gaps(obs: WheelObserver, cfg: Config, every: int) -> list[float]:
    """A loaded real plant, measured one period in `every` (the others coast); |speed error| per measurement."""
    plant = RobotPlant(cfg, DisturbanceConfig(slosh=False, drain=False, constant_load_n_m=0.03), Pose(0, 0, 0),
                       cfg.controller.period_ns * 1e-9)
    obs.reset(plant.encoder_counts()[0])
    errors = []
    for k in range(1, 1501):  # (ends on a measurement)
        u = 6.0 + 4.0 * np.sin(k * 0.01)
        plant.step(u, u)
        if k % every:
            obs.coast(u)
        else:
            errors.append(abs(obs.update(plant.encoder_counts()[0], u).speed_rad_s - float(plant.x[2])))
    return errors


def test_an_observer_measured_one_period_in_six_stays_on_the_motor() -> None:
    """Five coasted periods between measurements (a loop coasting on a loaded machine): the estimate
    stays within a few rad/s of the true speed; with the every-period gain it diverges."""
    cfg = load_config_file(CONFIGS / "asr.yaml")
    model = nominal_wheel_model(cfg)
    obs = WheelObserver(model, cfg.controller.observer)
    errors = _track_with_gaps(obs, cfg, 6)
    assert max(errors[50:]) < 5.0, max(errors[50:])
    assert obs.gap == 0
    fixed = WheelObserver(model, cfg.controller.observer)
    fixed.gains = (fixed.gains[0],) * len(fixed.gains)
    assert max(_track_with_gaps(fixed, cfg, 6)) > 1e3
