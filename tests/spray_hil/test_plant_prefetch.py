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


def _drain_run(prefetch: bool, steps: int) -> tuple[np.ndarray, RobotPlant]:
    cfg = load_builtin_config("asr")
    # a fast drain, so that the run crosses several 0.25 L re-discretizations while it sprays
    tank = cfg.robot.tank.model_copy(update={"drain_l_per_min": 600.0})
    cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"tank": tank})})
    traj = make_trajectory("straight", cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for("straight"), traj.initial_pose, 1e-3)
    out = []
    for k in range(steps):
        if prefetch:
            plant.prefetch()
        plant.step(8.0 + (k % 5) * 0.2, 7.5)  # fast enough to spray (and so to drain)
        out.append((*plant.x, plant.liquid_l))
    return np.array(out), plant


def test_prefetched_discretizations_change_nothing_and_are_the_ones_used(monkeypatch) -> None:  # noqa: ANN001
    computed: list[float] = []
    original = RobotPlant._discretization

    def counting(self: RobotPlant, liquid: float) -> list[float]:
        computed.append(liquid)
        return original(self, liquid)

    monkeypatch.setattr(RobotPlant, "_discretization", counting)
    plain, _ = _drain_run(prefetch=False, steps=1500)
    at_stops, computed[:] = list(computed), []
    ahead, _ = _drain_run(prefetch=True, steps=1500)
    assert np.array_equal(ahead, plain)  # bit for bit, liquid included
    assert len(at_stops) >= 5  # the construction's, then several 0.25 L bands drained
    # the same discretizations, each computed once: every one after the first was prepared by a
    # prefetch for exactly the liquid the inner loop stopped at (a miss would compute it twice);
    # the last may be one prepared for a band the run ended before
    assert computed[:len(at_stops)] == at_stops and len(computed) <= len(at_stops) + 1
