"""Fuzzy baseline: the documented rule table, the inference surface, the law, one closed-loop run."""

from __future__ import annotations

import numpy as np
import pytest

from spray_hil import fuzzy
from spray_hil.config import load_builtin_config, Config, ControllerConfig, FuzzyConfig
from spray_hil.controller import nominal_wheel_model
from spray_hil.fuzzy import CENTRES, GRID_POINTS, LABELS, FuzzyController, infer, lookup, memberships, rule_output, surface
from spray_hil.observer import WheelEstimate, WheelModel
from spray_hil.simulator import simulate
from spray_hil.wheel_law import WheelReference

REST = WheelEstimate(0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def model() -> WheelModel:
    return nominal_wheel_model(Config())


@pytest.fixture(scope="module")
def grid() -> np.ndarray:
    return np.array(surface()).reshape(GRID_POINTS, GRID_POINTS)


def make(model: WheelModel, **kw: float | bool) -> FuzzyController:
    return FuzzyController(model, ControllerConfig(kind="fuzzy", fuzzy=FuzzyConfig(**kw)))


def test_docstring_rule_table_is_the_rule_base() -> None:
    """The 7×7 table a reader checks in the module docstring is exactly what the code infers with."""
    doc = fuzzy.__doc__ or ""
    rows = [ln.split("|") for ln in doc.splitlines() if "|" in ln and ln.strip().split("|")[0].strip() in LABELS]
    assert len(rows) == 7
    for y_label, cells in ((r[0].strip(), r[1].split()) for r in rows):
        j = LABELS.index(y_label)
        assert [LABELS[rule_output(i, j)] for i in range(7)] == cells, y_label
    assert rule_output(3, 3) == 3 and rule_output(6, 6) == 6 and rule_output(0, 6) == 3 and rule_output(1, 0) == 0


def test_memberships_partition_unity_and_saturate() -> None:
    for v in np.linspace(-1.0, 1.0, 97):
        mu = memberships(float(v))
        assert sum(mu) == pytest.approx(1.0, abs=1e-12)
        assert sum(m > 0.0 for m in mu) <= 2
    assert memberships(5.0) == memberships(1.0) and memberships(1.0)[6] == 1.0
    assert memberships(-3.0)[0] == 1.0


@pytest.mark.parametrize("i", range(7))
@pytest.mark.parametrize("j", [0, 2, 3, 5, 6])
def test_surface_at_membership_centres_is_the_rule_consequent(i: int, j: int, grid: np.ndarray) -> None:
    # at two centres exactly one rule fires, fully: the output is its consequent's centre
    expected = CENTRES[rule_output(i, j)]
    assert infer(CENTRES[i], CENTRES[j]) == pytest.approx(expected, abs=1e-9)
    assert lookup(surface(), CENTRES[i], CENTRES[j]) == pytest.approx(expected, abs=1e-9)


def test_surface_is_odd_symmetric_and_monotone(grid: np.ndarray) -> None:
    np.testing.assert_allclose(grid, -grid[::-1, ::-1], atol=1e-12)  # F(−x, −y) = −F(x, y)
    np.testing.assert_allclose(grid, grid.T, atol=1e-12)  # F(x, y) = F(y, x)
    assert grid[GRID_POINTS // 2, GRID_POINTS // 2] == 0.0
    assert grid[-1, -1] == pytest.approx(1.0) and grid[0, 0] == pytest.approx(-1.0)
    diagonal = np.diag(grid)
    assert np.all(np.diff(diagonal) >= -1e-12)
    centre = diagonal[GRID_POINTS // 4 : 3 * GRID_POINTS // 4]  # |v| < 1/2: strictly increasing
    assert np.all(np.diff(centre) > 0.0)
    # off the diagonal min–max–centroid inference is only nearly monotone (documented bound)
    assert np.diff(grid, axis=0).min() > -0.01 and np.diff(grid, axis=1).min() > -0.01


def test_lookup_matches_full_inference_between_grid_points() -> None:
    rng = np.random.default_rng(11)
    table = surface()
    for x, y in rng.uniform(-1.2, 1.2, size=(40, 2)):
        assert lookup(table, float(x), float(y)) == pytest.approx(infer(float(x), float(y)), abs=2e-3)


def test_law_sign_and_rest(model: WheelModel) -> None:
    law = make(model, error_scale_rad=2.0, rate_scale_rad_s=20.0, output_scale_v=12.0, feedforward=False)
    assert law.voltage(WheelReference(0.5, 0.0, 0.0, 0.0), REST).voltage_v > 0.0
    assert law.voltage(WheelReference(-0.5, 0.0, 0.0, 0.0), REST).voltage_v < 0.0
    assert law.voltage(WheelReference(0.0, 5.0, 0.0, 0.0), REST).voltage_v > 0.0
    assert law.voltage(WheelReference(3.0, 0.0, 0.0, 0.0), WheelEstimate(3.0, 0.0, 0.0, 0.4)).voltage_v == 0.0
    # beyond the universe the output saturates at U (PB alone defuzzifies to exactly +1)
    assert law.voltage(WheelReference(50.0, 500.0, 0.0, 0.0), REST).voltage_v == pytest.approx(12.0)


def test_feedforward_adds_the_model_voltage(model: WheelModel) -> None:
    ref = WheelReference(0.0, 200.0, 30.0, 0.0)
    on_track = WheelEstimate(0.0, 200.0, 30.0, 0.0)
    k = model.coeffs
    with_ff = make(model, feedforward=True).voltage(ref, on_track).voltage_v
    assert with_ff == pytest.approx((k.a3 * 200.0 + k.a2 * 30.0) / k.c, rel=1e-12)
    assert make(model, feedforward=False).voltage(ref, on_track).voltage_v == 0.0


def test_integral_anti_windup_and_state_round_trip(model: WheelModel) -> None:
    law = make(model, integral_gain_v_per_rad_s=5.0, feedforward=False)
    ref = WheelReference(1.0, 0.0, 0.0, 0.0)
    for _ in range(100):
        law.applied(law.voltage(ref, REST).voltage_v)
    (integral,) = law.get_state()
    assert integral == pytest.approx(5.0 * 1.0 * 0.1, rel=1e-9)
    for _ in range(1000):
        raw = law.voltage(WheelReference(100.0, 0.0, 0.0, 0.0), REST).voltage_v
        law.applied(min(raw, 10.0))
    assert law.get_state() == (integral,)  # frozen while saturated
    other = make(model, integral_gain_v_per_rad_s=5.0, feedforward=False)
    other.set_state(law.get_state())
    probe = WheelReference(0.3, -1.0, 0.0, 0.0)
    assert other.voltage(probe, REST).voltage_v == law.voltage(probe, REST).voltage_v
    law.reset()
    assert law.get_state() == (0.0,)
    with pytest.raises(ValueError, match="expected 1 values"):
        law.set_state((0.0, 0.0))


def test_closed_loop_straight_line_paper() -> None:
    cfg = load_builtin_config("paper").with_controller("fuzzy")
    res = simulate(cfg, "straight", duration_s=3.0)
    path = res.trace.path_error_m
    assert path[0] == pytest.approx(1.0, abs=1e-6)
    assert path[-1] < 0.05 * path[0]
    assert np.all(np.isfinite(res.trace.voltage_v))
