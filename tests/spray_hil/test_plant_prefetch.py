"""RobotPlant.prefetch: the next white-noise block drawn ahead gives the same motion, bit for bit."""

from __future__ import annotations

import numpy as np

from spray_hil.config import load_builtin_config
from spray_hil.plant import RobotPlant
from spray_hil.trajectories import make_trajectory


def _run(prefetch: bool, steps: int = 2600) -> np.ndarray:
    cfg = load_builtin_config("asr")
    # a short noise period, so that the run crosses several blocks
    dist = cfg.disturbance_for("straight").model_copy(update={"white_noise_period_s": 0.001})
    traj = make_trajectory("straight", cfg.scenario)
    plant = RobotPlant(cfg, dist, traj.initial_pose, 1e-3)
    out = []
    for k in range(steps):
        if prefetch:
            plant.prefetch()
        plant.step(6.0 + (k % 7) * 0.1, 5.5)
        out.append(plant.x.copy())
    return np.array(out)


def test_prefetched_noise_blocks_change_nothing() -> None:
    assert np.array_equal(_run(prefetch=True), _run(prefetch=False))
