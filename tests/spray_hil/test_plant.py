"""RobotPlant between its period boundaries: a command latched part-way into a period, counts latched off the grid."""

from __future__ import annotations

import math

import pytest

from spray_hil.config import DisturbanceConfig, load_config_file
from spray_hil.kinematics import Pose
from spray_hil.plant import RobotPlant

from conftest_paths import CONFIGS


def test_a_switch_at_the_periods_start_or_end_is_a_plain_step_and_in_between_lies_between() -> None:
    """``step_switching``: switching after 0 physics steps is ``step`` with the new voltages, after all of
    them ``step`` with the old ones, bit for bit; in between the motion lies between the two."""
    cfg = load_config_file(CONFIGS / "paper.yaml")
    cfg = cfg.model_copy(update={"physics": cfg.physics.model_copy(update={"substeps": 4})})
    dist = DisturbanceConfig(slosh=False, drain=False)

    def run(how: str, j: int = 0) -> RobotPlant:
        p = RobotPlant(cfg, dist, Pose(0, 0, 0), 1e-3)
        for _ in range(50):
            p.step(6.0, 6.0)
        if how == "switch":
            p.step_switching(6.0, 6.0, -6.0, -6.0, j)
        else:
            p.step(*((6.0, 6.0) if how == "old" else (-6.0, -6.0)))
        return p

    assert run("switch", 0).x.tolist() == run("new").x.tolist()
    assert run("switch", 4).x.tolist() == run("old").x.tolist()
    speeds = [float(run("switch", j).x[2]) for j in range(5)]
    assert speeds == sorted(speeds) and len(set(speeds)) == 5  # later switch, more speed kept


def test_the_counts_a_fraction_of_a_period_ahead_are_the_shafts_at_their_speed() -> None:
    cfg = load_config_file(CONFIGS / "paper.yaml")
    p = RobotPlant(cfg, DisturbanceConfig(slosh=False, drain=False), Pose(0, 0, 0), 1e-3)
    for _ in range(200):
        p.step(6.0, 3.0)
    assert p.encoder_counts_at(0.0) == p.encoder_counts()
    per_rad = cfg.drive.encoder_counts_per_rev / (2 * math.pi)
    for i, (now, ahead) in enumerate(zip(p.encoder_counts(), p.encoder_counts_at(0.7e-3))):
        assert float(p.x[2 + i]) > 10.0  # turning
        assert ahead - now == pytest.approx(float(p.x[2 + i]) * 0.7e-3 * per_rad, abs=1.0)
