"""The offline loop as one kernel: the same bits as the Python loop, compiled or not."""

from __future__ import annotations

import numpy as np
import pytest

from spray_hil import offline_kernel
from spray_hil.config import Config, ScenarioName, load_builtin_config
from spray_hil.controller import TrackingController
from spray_hil.errors import ConfigError
from spray_hil.metrics import RunTrace
from spray_hil.plant import RobotPlant
from spray_hil.plant_kernel import jit_available
from spray_hil.simulator import cycles_for, simulate
from spray_hil.trajectories import make_trajectory

SCENARIOS: tuple[ScenarioName, ...] = ("straight", "circle", "curve", "rows")
FIELDS = ("t_s", "pose", "reference", "path_error_m", "voltage_v", "current_a", "sliding_s", "motor_speed_rad_s")
needs_numba = pytest.mark.skipif(not jit_available(), reason="numba is not installed: the compiled kernel is optional")


def with_kind(cfg: Config, kind: str) -> Config:
    return cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"kind": kind})})


def rows_of(trace: RunTrace) -> np.ndarray:
    """The trace as the kernel's (n, 16) rows; the path column is filled after the loop, so zero it."""
    cols = [trace.t_s[:, None], trace.pose, trace.reference, np.zeros((trace.t_s.size, 1)), trace.voltage_v,
            trace.current_a, trace.sliding_s, trace.motor_speed_rad_s]
    return np.hstack(cols)


def pure_python_kernel(cfg: Config, scenario: ScenarioName, duration_s: float) -> np.ndarray:
    traj = make_trajectory(scenario, cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for(scenario), traj.initial_pose, cfg.controller.period_ns * 1e-9, jit=False)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    return offline_kernel.run_offline(ctrl, plant, traj, cycles_for(cfg, duration_s), compiled=False)


@pytest.mark.parametrize("config", ["asr", "paper"])
@pytest.mark.parametrize("kind", ["ssmc", "smc", "pid", "fuzzy"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_pure_python_kernel_is_the_python_loop_bit_for_bit(config: str, kind: str, scenario: ScenarioName) -> None:
    cfg = with_kind(load_builtin_config(config), kind)
    rows = pure_python_kernel(cfg, scenario, 2.5)
    rows[:, 7] = 0.0
    expected = rows_of(simulate(cfg, scenario, 2.5, kernel=False).trace)
    assert rows.shape == expected.shape
    assert np.array_equal(rows, expected)


@needs_numba
@pytest.mark.parametrize("config", ["asr", "paper"])
@pytest.mark.parametrize("kind", ["ssmc", "smc", "pid", "fuzzy"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_compiled_kernel_is_the_python_loop_bit_for_bit(config: str, kind: str, scenario: ScenarioName) -> None:
    cfg = with_kind(load_builtin_config(config), kind)
    # long enough for several white-noise blocks and, on the asr config, re-discretizations as the tank drains
    duration = 12.0
    fast = simulate(cfg, scenario, duration, kernel=True)
    slow = simulate(cfg, scenario, duration, kernel=False)
    for field in FIELDS:
        assert np.array_equal(getattr(fast.trace, field), getattr(slow.trace, field)), field
    assert fast.metrics == slow.metrics


@needs_numba
def test_kernel_resumes_after_every_plant_refresh() -> None:
    """The tank drains through several 0.25 L steps: each is a return to Python and a resume mid-period."""
    cfg = load_builtin_config("asr")
    traj = make_trajectory("rows", cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for("rows"), traj.initial_pose, cfg.controller.period_ns * 1e-9, jit=True)
    before = plant.liquid_l
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    n = cycles_for(cfg, 40.0)
    rows = offline_kernel.run_offline(ctrl, plant, traj, n)
    assert before - plant.liquid_l > 2 * 0.25  # at least two re-discretizations happened
    expected = rows_of(simulate(cfg, "rows", 40.0, kernel=False).trace)
    rows[:, 7] = 0.0
    assert np.array_equal(rows, expected)


@needs_numba
def test_progress_reports_as_the_python_loop() -> None:
    cfg = load_builtin_config("asr")
    calls: dict[bool, list[tuple[int, int]]] = {True: [], False: []}
    for kernel in (True, False):
        simulate(cfg, "straight", 1.0, progress=lambda k, n, kernel=kernel: calls[kernel].append((k, n)), kernel=kernel)
    assert calls[True] == calls[False]
    assert calls[True][-1] == (500, 500)


def test_laws_outside_the_kernel_run_in_the_python_loop() -> None:
    cfg = with_kind(load_builtin_config("asr"), "ssmc-literal")
    assert not offline_kernel.supports("ssmc-literal", make_trajectory("straight", cfg.scenario))
    with pytest.raises(ConfigError, match="no compiled kernel for controller 'ssmc-literal'"):
        simulate(cfg, "straight", 0.1, kernel=True)
    assert simulate(cfg, "straight", 0.01).trace.t_s.size == 5


@pytest.mark.parametrize("kind", ["pid", "fuzzy"])
def test_baseline_state_carried_into_the_kernel(kind: str) -> None:
    """A controller that already ran in Python hands its integrator and filter to the kernel."""
    cfg = with_kind(load_builtin_config("asr"), kind)
    traj = make_trajectory("curve", cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for("curve"), traj.initial_pose, cfg.controller.period_ns * 1e-9, jit=False)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    for k in range(5):
        ctrl.step(k * ctrl.period_ns, plant.encoder_counts())
    ctrl.laws[0].set_state((0.7, 0.3) if kind == "pid" else (0.7,))
    ctrl.laws[1].set_state((-0.2, 0.1) if kind == "pid" else (-0.2,))
    cs, _cp, _seg, table = offline_kernel.kernel_constants(ctrl, plant, traj)
    assert (cs[offline_kernel._I_L], cs[offline_kernel._I_R]) == (0.7, -0.2)
    if kind == "pid":
        assert (cs[offline_kernel._RATE_F_L], cs[offline_kernel._RATE_F_R]) == (0.3, 0.1)
    else:
        assert len(table) == 121 * 121


@pytest.mark.parametrize("kind", ["pid", "fuzzy", "ssmc"])
def test_non_finite_law_output_is_counted(kind: str) -> None:
    """A NaN in the observer state makes every law output NaN: each cycle is counted and sent as 0 V."""
    cfg = with_kind(load_builtin_config("paper"), kind)
    traj = make_trajectory("straight", cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for("straight"), traj.initial_pose, cfg.controller.period_ns * 1e-9, jit=False)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    ctrl.observers[0].set_state((float("nan"), 0.0, 0.0, 0.0))
    ctrl._started = True
    rows, nonfinite = offline_kernel.run_offline_counted(ctrl, plant, traj, 20, compiled=False)
    assert nonfinite == 20
    assert np.all(rows[:, 8:10] == 0.0)
    ctrl.reset(plant.encoder_counts())
    assert offline_kernel.run_offline_counted(ctrl, plant, traj, 20, compiled=False)[1] == 0


def test_vectorized_straight_path_distance_is_the_scalar_one() -> None:
    traj = make_trajectory("straight", load_builtin_config("asr").scenario)
    rng = np.random.default_rng(3)
    x, y = rng.normal(0.0, 2.0, 500), rng.normal(1.0, 0.5, 500)
    assert np.array_equal(traj.path_distances(x, y), [traj.path_distance(float(a), float(b)) for a, b in zip(x, y)])


def test_a_current_commanded_drive_runs_in_the_python_loop() -> None:
    """The CST drive front-end (docs/cia402.md) is not in the compiled kernel: supports() says so."""
    cfg = load_builtin_config("asr-cia402")
    line = make_trajectory("straight", cfg.scenario)
    assert offline_kernel.supports("ssmc", line, "voltage") and not offline_kernel.supports("ssmc", line, "current")
    with pytest.raises(ConfigError, match="with drive.command 'current'"):
        simulate(cfg, "straight", 0.1, kernel=True)
    res = simulate(cfg, "straight", 0.2)
    assert res.trace.t_s.size == 100 and np.abs(res.trace.voltage_v).max() > 1.0  # amps: the start's full push
