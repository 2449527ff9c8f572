"""The issue's acceptance claims, as closed-loop simulations on both shipped configs."""

from __future__ import annotations

from functools import lru_cache

import pytest

from spray_hil.config import Config, load_config_file, with_overrides
from spray_hil.motor import top_speed_m_s
from spray_hil.simulator import simulate

from conftest_paths import CONFIGS

PAPER_SCENARIOS = ("straight", "circle", "curve")


@lru_cache(maxsize=None)
def config(name: str) -> Config:
    return load_config_file(CONFIGS / f"{name}.yaml")


@lru_cache(maxsize=None)
def metrics(name: str, scenario: str, controller: str) -> dict:
    return simulate(config(name).with_controller(controller), scenario).metrics  # type: ignore[arg-type]


def test_paper_straight_line_reached_within_1_5_s_and_held() -> None:
    m = metrics("paper", "straight", "ssmc")
    assert config("paper").scenario.settle_tolerance_m <= 0.05  # "a few centimetres"
    assert m["path_settling_time_s"] is not None and m["path_settling_time_s"] <= 1.5
    assert m["settling_time_s"] is not None  # and it stays on the moving reference point too


def test_asr_straight_line_settles_no_faster_than_its_top_speed_allows() -> None:
    m = metrics("asr", "straight", "ssmc")
    bound = 1.0 / top_speed_m_s(config("asr"))  # the line is 1 m away from P(0)
    assert bound == pytest.approx(1.85, abs=0.01)
    assert m["path_settling_time_s"] is not None and bound < m["path_settling_time_s"] < 6.0


@pytest.mark.parametrize("name", ["paper", "asr"])
def test_ssmc_chatters_ten_times_less_than_sgn_smc_with_no_worse_error(name: str) -> None:
    ss, smc = metrics(name, "curve", "ssmc"), metrics(name, "curve", "smc")
    assert smc["control_total_variation_v_per_s"] >= 10 * ss["control_total_variation_v_per_s"]
    assert ss["rms_position_error_m"] <= smc["rms_position_error_m"]


@pytest.mark.parametrize("name", ["paper", "asr"])
@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_ssmc_error_after_settling_beats_fuzzy_and_pid(name: str, scenario: str) -> None:
    ss = metrics(name, scenario, "ssmc")["rms_position_error_m"]
    for other in ("fuzzy", "pid"):
        assert ss < metrics(name, scenario, other)["rms_position_error_m"], other


@pytest.mark.parametrize("name", ["paper", "asr"])
@pytest.mark.parametrize("change", [
    {"mismatch": -0.2}, {"mismatch": 0.2}, {"controller": {"rate_hz": 250.0}}, {"controller": {"rate_hz": 2000.0}},
])
def test_ssmc_stays_stable_under_mismatch_and_across_rates(name: str, change: dict) -> None:
    cfg = config(name)
    if "mismatch" in change:
        dist = cfg.disturbance_for("curve").model_dump()
        dist["motor_mismatch"] = change["mismatch"]
        cfg = with_overrides(cfg, {"scenario": {"disturbance": {"curve": dist}}})
    else:
        cfg = with_overrides(cfg, change)
    res = simulate(cfg, "curve", 8.0)
    m = res.metrics
    assert m["path_settling_time_s"] is not None  # converged onto the path and stayed
    assert m["final_position_error_m"] < 2 * cfg.scenario.settle_tolerance_m
    assert m["peak_voltage_v"] < cfg.drive.supply_voltage_v
