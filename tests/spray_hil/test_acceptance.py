"""The issue's acceptance claims, as closed-loop simulations on both shipped configs."""

from __future__ import annotations

from functools import lru_cache

import pytest

from spray_hil.config import Config, load_config_file, with_overrides
from spray_hil.motor import top_speed_m_s
from spray_hil.simulator import simulate

from conftest_paths import CONFIGS



@lru_cache(maxsize=None)
def config(name: str) -> Config:
    return load_config_file(CONFIGS / f"{name}.yaml")


@lru_cache(maxsize=None)
def metrics(name: str, scenario: str, controller: str) -> dict:
    return simulate(config(name).with_law(controller), scenario).metrics  # type: ignore[arg-type]


def test_every_controller_on_both_configs_runs_under_the_70_w_drives_limits() -> None:
    """Issue 10 item 1: equal actuator limits, and they bind every law (no 50 A baseline)."""
    limits = {(c.drive.supply_voltage_v, c.drive.current_limit_a, c.controller.voltage_margin) for c in map(config, ("paper", "asr"))}
    assert limits == {(24.0, 5.5, 0.95)}
    assert 70.0 / 24.0 < 5.5 < 2 * 70.0 / 24.0  # peak below twice the rated current
    for name in ("paper", "asr"):
        for law in ("pid", "fuzzy", "ssmc"):
            assert metrics(name, "circle", law)["peak_current_a"] < 5.5 * 1.02  # the drive's current loop holds


def test_paper_straight_line_reached_within_1_5_s_and_held() -> None:
    m = metrics("paper", "straight", "ssmc-paper")  # the paper's claim, for the paper's surface
    assert config("paper").scenario.settle_tolerance_m <= 0.05  # "a few centimetres"
    assert m["path_settling_time_s"] is not None and m["path_settling_time_s"] <= 1.5
    assert m["settling_time_s"] is not None  # and it stays on the moving reference point too


def test_asr_straight_line_settles_no_faster_than_its_top_speed_allows() -> None:
    m = metrics("asr", "straight", "ssmc")
    bound = 1.0 / top_speed_m_s(config("asr"))  # the line is 1 m away from P(0)
    assert bound == pytest.approx(1.85, abs=0.01)
    assert m["path_settling_time_s"] is not None and bound < m["path_settling_time_s"] < 6.0


ROBUST_BETA_V = 1.0  # sgn gain that dominates the residual disturbance on both configs


@pytest.mark.parametrize("name", ["paper", "asr"])
def test_ssmc_chatters_ten_times_less_than_sgn_smc_at_a_robust_gain(name: str) -> None:
    """The paper's claim, with the switching gain a conventional design picks to cover the disturbance."""
    cfg = with_overrides(config(name), {"controller": {"smc": {"beta_v": ROBUST_BETA_V}}})
    ss = metrics(name, "curve", "ssmc")
    smc = simulate(cfg.with_controller("smc"), "curve").metrics
    assert smc["control_total_variation_v_per_s"] >= 10 * ss["control_total_variation_v_per_s"]
    if name == "paper":  # on asr the robust sgn law is the more precise one (docs/results.md says so)
        assert ss["rms_position_error_m"] <= smc["rms_position_error_m"]


@pytest.mark.parametrize("name", ["paper", "asr"])
def test_tuned_sgn_smc_has_a_small_gain_and_still_more_chattering(name: str) -> None:
    """Honestly tuned, sgn-SMC's gain is small, and its total variation is 1.5–3× the tuned SSMC's,
    not the 10× of a robust gain (docs/results.md: the chattering claim depends on the switching gain)."""
    ss, smc = metrics(name, "curve", "ssmc"), metrics(name, "curve", "smc")
    assert config(name).controller.smc.beta_v < 0.2
    assert ss["control_total_variation_v_per_s"] < smc["control_total_variation_v_per_s"] < 10 * ss["control_total_variation_v_per_s"]


# Where the paper's "more precise than fuzzy control" claim survives honest tuning of every law
# under equal limits (tuned ssmc); the other cases (paper straight vs both, paper circle vs PID,
# asr circle vs PID, asr curve vs both) are reported with their numbers in docs/results.md.
HOLDS = [
    ("asr", "straight", "fuzzy"), ("asr", "straight", "pid"), ("asr", "circle", "fuzzy"),
    ("paper", "circle", "fuzzy"), ("paper", "curve", "fuzzy"), ("paper", "curve", "pid"),
]


@pytest.mark.parametrize(("name", "scenario", "other"), HOLDS)
def test_ssmc_error_after_settling_beats_the_baseline(name: str, scenario: str, other: str) -> None:
    assert metrics(name, scenario, "ssmc")["rms_position_error_m"] < metrics(name, scenario, other)["rms_position_error_m"]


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
