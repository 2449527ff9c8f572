"""The fast plant against a solve_ivp integration of the same continuous plant, in closed loop.

This validates the exact-ZOH integration of :mod:`spray_hil.plant`: on the
linear plant (paper config: no loads) the two agree to nanometres; with the
robot's nonlinear loads (rolling resistance, Coulomb friction, current limit),
which the fast plant holds over each physics substep, the difference is
sub-millimetre and halves when the substeps double (first order in the hold,
nothing else). It also checks the numba and pure-Python inner loops give the
same bits. No timing is asserted.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spray_hil.config import Config, DisturbanceConfig, load_builtin_config, load_config_file, with_overrides
from spray_hil.errors import ConfigError, SprayHilError
from spray_hil.kinematics import Pose
from spray_hil.plant import RobotPlant
from spray_hil.plant_kernel import jit_available
from spray_hil.bench.sim import ContinuousPlant, comparison_config, reference_simulate, trajectory_difference
from spray_hil.simulator import simulate

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DURATION_S = 1.0


def _quiet(name: str, substeps: int) -> Config:
    # ssmc-paper: its gentle surface never reaches the 5.5 A current limit, so the paper plant stays linear
    cfg = load_config_file(CONFIGS / f"{name}.yaml").with_law("ssmc-paper")
    return with_overrides(comparison_config(cfg), {"physics": {"substeps": substeps}})


def test_linear_plant_matches_the_continuous_ode_to_nanometres() -> None:
    cfg = _quiet("paper", 4)
    ref = reference_simulate(cfg, "straight", DURATION_S)
    trace = simulate(cfg, "straight", DURATION_S).trace
    diff = trajectory_difference(trace, ref)
    assert trace.t_s.size == ref.t_s.size == 1000
    # the robot really moved (about 0.7 m towards the line): the agreement is not trivial
    assert math.hypot(*(ref.pose[-1, :2] - ref.pose[0, :2])) > 0.3
    assert diff["max_position_mm"] < 1e-3
    assert diff["max_heading_mrad"] < 1e-6
    assert diff["max_voltage_v"] < 1e-3


def test_nonlinear_loads_differ_only_by_the_first_order_hold() -> None:
    coarse, fine = _quiet("asr", 2), _quiet("asr", 8)
    ref = reference_simulate(coarse, "straight", DURATION_S)
    d_coarse = trajectory_difference(simulate(coarse, "straight", DURATION_S).trace, ref)
    d_fine = trajectory_difference(simulate(fine, "straight", DURATION_S).trace, ref)
    assert d_coarse["max_position_mm"] < 1.0
    assert d_fine["max_position_mm"] < 0.25
    # 4× the substeps → a quarter of the difference (it is the load hold, the linear part is exact)
    ratio = d_fine["max_position_mm"] / d_coarse["max_position_mm"]
    assert 0.2 < ratio < 0.3
    # the encoder sees the same motion: voltages agree up to a count's worth of quantization
    assert d_coarse["max_voltage_v"] < 0.5


def test_reference_refuses_disturbed_plant() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    with pytest.raises(ConfigError, match="without disturbances"):
        ContinuousPlant(cfg, cfg.disturbance_for("straight"))


def test_plant_rejects_non_finite_commands() -> None:
    cfg = load_config_file(CONFIGS / "asr.yaml")
    plant = RobotPlant(cfg, DisturbanceConfig(), Pose(0.0, 0.0, 0.0), 1e-3, jit=False)
    with pytest.raises(SprayHilError, match="finite"):
        plant.step(math.nan, 0.0)


@pytest.mark.skipif(not jit_available(), reason="numba is not installed: the compiled inner loop is optional")
def test_compiled_and_python_inner_loops_give_the_same_bits() -> None:
    cfg = with_overrides(load_config_file(CONFIGS / "asr.yaml"), {"robot": {"tank": {"drain_l_per_min": 120.0}}})
    # every load at once; the fast drain re-discretizes several times
    dist = DisturbanceConfig(
        white_noise_paper_units=100.0, sine_paper_units=500.0, rough_soil_std_n_m=0.1, motor_mismatch=0.05,
        constant_load_n_m=0.05, slosh=True, drain=True,
    )
    plants = [RobotPlant(cfg, dist, Pose(0.1, -0.2, 0.3), 1e-3, jit=jit) for jit in (False, True)]
    rng = np.random.default_rng(3)
    for _ in range(1500):
        u = (float(rng.uniform(-5.0, 30.0)), float(rng.uniform(-5.0, 30.0)))
        for p in plants:
            p.step(*u)
        a, b = plants
        assert np.array_equal(a.x, b.x)
        assert a.pose == b.pose and a.encoder_counts() == b.encoder_counts()
        assert a.snapshot() == b.snapshot()
    assert plants[0].liquid_l < cfg.robot.tank.initial_l - 1.0  # type: ignore[union-attr]


def test_every_law_is_timed_through_the_compiled_loop() -> None:
    from spray_hil.bench.sim import LAWS, time_laws

    speeds = time_laws(load_builtin_config("paper"), 0.2)
    assert tuple(speeds) == LAWS and all(v > 0.0 for v in speeds.values())
