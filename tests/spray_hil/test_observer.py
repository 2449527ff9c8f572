"""The observer recovers speed, acceleration and a constant load from quantized counts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from spray_hil.config import Config, DisturbanceConfig, load_config_file
from spray_hil.controller import nominal_wheel_model
from spray_hil.kinematics import Pose
from spray_hil.observer import (
    GAIN_HORIZON, INTERVAL_STEPS, N_INTERVALS, NOMINAL_INTERVAL, WheelModel, WheelObserver, augmented, discretize,
    interval_index, kalman_gains,
)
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


def test_the_interval_table_is_the_exact_discretization_and_the_period_its_own_row() -> None:
    cfg = load_config_file(CONFIGS / "paper.yaml")
    model = nominal_wheel_model(cfg)
    obs = WheelObserver(model, cfg.controller.observer)
    assert len(obs.intervals) == N_INTERVALS
    assert obs.intervals[NOMINAL_INTERVAL] == obs._fg  # on the grid: the period's own numbers, bit for bit
    for i in (1, 5, 24, 2 * INTERVAL_STEPS):
        phi, gamma = discretize(model.coeffs, model.period_s * i / INTERVAL_STEPS)
        row = np.array(obs.intervals[i]).reshape(3, 5)
        assert np.allclose(row[:, :3], phi, rtol=1e-12, atol=1e-15) and np.allclose(row[:, 4], gamma, rtol=1e-12, atol=1e-18)
        assert np.allclose(row[:, 3], gamma, rtol=1e-12, atol=1e-18)  # d enters where the voltage does
    assert interval_index(0, 1e6) == NOMINAL_INTERVAL


@given(change_ns=st.floats(-5e6, 5e6), more_ns=st.floats(0, 1e6), period_ns=st.sampled_from([1e6, 2e6, 5e5]))
def test_interval_index_is_the_nearest_step_clamped_and_monotone(change_ns: float, more_ns: float, period_ns: float) -> None:
    i = interval_index(change_ns, period_ns)
    assert 1 <= i <= 2 * INTERVAL_STEPS and type(i) is int
    assert interval_index(change_ns + more_ns, period_ns) >= i
    step = period_ns / INTERVAL_STEPS
    if step <= period_ns + change_ns <= 2 * period_ns:
        assert abs(i * step - (period_ns + change_ns)) <= step / 2 * (1 + 1e-9)


def test_samples_off_the_grid_are_propagated_over_their_own_interval() -> None:
    """A motor sampled at uneven times (one SYNC in nine 0.6 periods late, the voltage applied at each
    sample): the observer told the intervals keeps its speed estimate on the motor; the one that
    assumes the grid is kicked at every late sample."""
    cfg = load_config_file(CONFIGS / "paper.yaml")
    model = nominal_wheel_model(cfg)
    period_ns = cfg.controller.period_ns
    told, blind = WheelObserver(model, cfg.controller.observer), WheelObserver(model, cfg.controller.observer)
    f_true = {}

    def truth(interval_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if interval_ns not in f_true:
            f_true[interval_ns] = discretize(model.coeffs, interval_ns * 1e-9)
        return f_true[interval_ns]

    x = np.zeros(3)
    told.reset(0)
    blind.reset(0)
    last_late, u_prev = 0, 0.0
    errors: dict[str, list[float]] = {"told": [], "blind": []}
    for k in range(1, 1500):
        # the sample at the step's end, 0.6 periods late one time in nine (a whole step of 62.5 µs at 1 kHz)
        late = int(0.625 * period_ns) if k % 9 == 0 else 0
        phi, gamma = truth(period_ns + late - last_late)
        u = 4.0 + 2.0 * np.sin(k / 40.0)
        x = phi @ x + gamma * u_prev  # u_prev acted since the last sample
        counts = int(np.floor(x[0] * model.counts_per_rad))
        e_told = told.update(counts, u_prev, interval_index(late - last_late, period_ns))
        e_blind = blind.update(counts, u_prev)
        if k > 500:
            errors["told"].append(abs(e_told.speed_rad_s - x[1]))
            errors["blind"].append(abs(e_blind.speed_rad_s - x[1]))
        last_late, u_prev = late, u
    assert max(errors["told"]) < 0.2 * max(errors["blind"]), (max(errors["told"]), max(errors["blind"]))
    assert np.mean(errors["told"]) < 0.5 * np.mean(errors["blind"])
