"""The observer recovers speed, acceleration and a constant load from quantized counts."""

from __future__ import annotations

import numpy as np
import pytest

from spray_hil.config import DisturbanceConfig, load_config_file
from spray_hil.controller import nominal_wheel_model
from spray_hil.kinematics import Pose
from spray_hil.observer import WheelObserver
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
