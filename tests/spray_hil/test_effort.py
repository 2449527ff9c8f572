"""Gain scales and effort points (spray_hil/effort.py), the ssmc-paper variant and its analysis."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from spray_hil.analysis import analyze
from spray_hil.config import COMPARED_LAWS, Config, load_config_file, with_overrides
from spray_hil.effort import EffortPoint, dominates, dominating, effort_point, rms_current_a, scaled_overrides
from spray_hil.errors import ConfigError
from spray_hil.simulator import simulate

from conftest_paths import CONFIGS


@lru_cache(maxsize=None)
def config(name: str) -> Config:
    return load_config_file(CONFIGS / f"{name}.yaml")


@pytest.mark.parametrize("name", ["paper", "asr"])
def test_ssmc_paper_is_the_ssmc_law_on_the_papers_surface(name: str) -> None:
    cfg = config(name)
    v = cfg.with_law("ssmc-paper")
    assert v.controller.kind == "ssmc"
    assert (v.controller.ssmc.c1, v.controller.ssmc.c2) == (6.5, 25.0)
    assert v.controller.ssmc == cfg.controller.ssmc_paper
    assert cfg.with_law("pid") == cfg.with_controller("pid")
    # the tuned law differs from the paper's: otherwise the side-by-side report says nothing
    assert cfg.controller.ssmc != cfg.controller.ssmc_paper


@pytest.mark.parametrize("law", COMPARED_LAWS)
def test_gain_scale_one_is_the_configured_law(law: str) -> None:
    cfg = config("paper")
    scaled = with_overrides(cfg.with_law(law), {"controller": scaled_overrides(cfg, law, 1.0)})  # type: ignore[arg-type]
    assert scaled.controller == cfg.with_law(law).controller  # type: ignore[arg-type]


@given(st.floats(0.05, 20.0))
def test_sliding_mode_gain_scale_scales_every_error_pole(g: float) -> None:
    cfg = config("asr")
    base = cfg.controller.ssmc
    p = scaled_overrides(cfg, "ssmc", g)["ssmc"]
    before = np.sort_complex(np.append(np.roots([1.0, base.c1, base.c2]), -base.reaching_rate_per_s))
    after = np.sort_complex(np.append(np.roots([1.0, p["c1"], p["c2"]]), -p["reaching_rate_per_s"]))
    assert np.allclose(after, g * before, rtol=1e-9)


def test_pid_and_fuzzy_gain_scale_multiply_the_small_signal_gains() -> None:
    cfg = config("paper")
    pid, fz = scaled_overrides(cfg, "pid", 2.0)["pid"], scaled_overrides(cfg, "fuzzy", 2.0)["fuzzy"]
    c = cfg.controller
    assert pid["kp_v_per_rad"] == 2 * c.pid.kp_v_per_rad and pid["kd_v_s_per_rad"] == 2 * c.pid.kd_v_s_per_rad
    assert pid["derivative_filter_hz"] == c.pid.derivative_filter_hz
    assert fz["error_scale_rad"] == c.fuzzy.error_scale_rad / 2 and fz["output_scale_v"] == c.fuzzy.output_scale_v


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_gain_scale_must_be_positive(bad: float) -> None:
    with pytest.raises(ConfigError, match="gain scale"):
        scaled_overrides(config("paper"), "ssmc", bad)


def _p(err: float, tv: float, i: float) -> EffortPoint:
    return EffortPoint("x", 1.0, err, tv, i, i)


def test_dominance() -> None:
    a = _p(1.0, 10.0, 1.0)
    assert dominates(_p(0.5, 10.0, 1.0), a)
    assert not dominates(a, a)  # never itself
    assert not dominates(_p(0.5, 11.0, 1.0), a)  # less error bought with more effort: a trade, not a win
    assert not dominates(_p(math.nan, 1.0, 0.1), a)
    assert dominating(a, [_p(0.5, 9.0, 0.9), _p(2.0, 1.0, 0.1)]) == [_p(0.5, 9.0, 0.9)]


def test_a_higher_gain_scale_buys_less_error_with_more_effort() -> None:
    """On the paper config's curve the SSMC's front runs as a front should (a real closed loop)."""
    cfg = config("paper")
    pts = []
    for g in (0.5, 2.0):
        run_cfg = with_overrides(cfg.with_law("ssmc-paper"), {"controller": scaled_overrides(cfg, "ssmc-paper", g)})
        res = simulate(run_cfg, "curve", 4.0)
        pts.append(effort_point("ssmc-paper", g, res.trace, res.metrics))
        assert pts[-1].rms_current_a == pytest.approx(float(np.sqrt(np.mean(res.trace.current_a**2))))
        assert pts[-1].rms_current_a == rms_current_a(res.trace) <= pts[-1].peak_current_a
    low, high = pts
    assert high.rms_error_m < low.rms_error_m
    assert high.total_variation_v_per_s > low.total_variation_v_per_s


@pytest.mark.parametrize("name", ["paper", "asr"])
def test_analyze_covers_the_tuned_and_the_papers_ssmc(name: str) -> None:
    cfg = config(name)
    by = {e.label: e for e in analyze(cfg)}
    for label in ("ssmc", "ssmc (plant -20%)", "ssmc (plant +20%)", "ssmc-paper", "ssmc-paper (plant -20%)", "ssmc-paper (plant +20%)"):
        assert by[label].stable, label
    assert by["ssmc"].spectral_radius != by["ssmc-paper"].spectral_radius  # two different laws analysed
    assert not by["ssmc-literal"].stable
