"""RobotPlant.save / restore: steps undone bit for bit, across noise blocks and re-discretizations."""

from __future__ import annotations

import numpy as np
import pytest

from spray_hil.config import load_builtin_config
from spray_hil.plant import RobotPlant
from spray_hil.trajectories import make_trajectory


def _plant(jit: bool | None) -> RobotPlant:
    cfg = load_builtin_config("asr")
    # short noise blocks and a fast drain: the steps undone cross both kinds of refresh
    tank = cfg.robot.tank.model_copy(update={"drain_l_per_min": 600.0})
    cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"tank": tank})})
    dist = cfg.disturbance_for("straight").model_copy(update={"white_noise_period_s": 0.001})
    return RobotPlant(cfg, dist, make_trajectory("straight", cfg.scenario).initial_pose, 2e-3, jit=jit)


def _state(plant: RobotPlant) -> tuple[float, ...]:
    pose = plant.pose
    return (*plant.x.tolist(), plant.liquid_l, plant.t_s, pose.x_m, pose.y_m, pose.theta_rad)


@pytest.mark.parametrize("jit", [False, None])
def test_restore_undoes_the_steps_since_save_bit_for_bit(jit: bool | None) -> None:
    plant = _plant(jit)
    for _ in range(300):  # moving and spraying
        plant.step(9.0, 8.5)
    saved, before = plant.save(), _state(plant)
    for k in range(400):  # the steps to undo: other voltages, several blocks and 0.25 L bands
        plant.prefetch()
        plant.step(-4.0 + k * 0.01, 12.0)
    assert _state(plant) != before
    plant.restore(saved)
    assert _state(plant) == before
    # and the future after the restore is the one the plant had without the undone steps
    fresh = _plant(jit)
    for _ in range(300):
        fresh.step(9.0, 8.5)
    for _ in range(500):
        plant.step(7.0, 7.5)
        fresh.step(7.0, 7.5)
    assert _state(plant) == _state(fresh)
    assert np.array_equal(plant.x, fresh.x)


def test_a_restored_state_can_be_restored_again() -> None:
    plant = _plant(False)
    saved = plant.save()
    before = _state(plant)
    for _ in range(3):
        for _ in range(50):
            plant.step(12.0, 12.0)
        plant.restore(saved)  # the saved copy itself is not advanced by the steps after a restore
        assert _state(plant) == before
