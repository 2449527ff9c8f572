"""Sliding mode laws: eq. 19 as derived, the discrete reaching law holds, the literal law is unstable."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.analysis import analyze, closed_loop_eigenvalues, literal_ideal_eigenvalues
from spray_hil.config import Config, load_config_file
from spray_hil.controller import nominal_wheel_model
from spray_hil.motor import coefficients
from spray_hil.observer import WheelEstimate
from spray_hil.sliding_mode import (
    ConventionalSlidingMode,
    SmoothSlidingMode,
    equivalent_control,
    sliding_surface,
)
from spray_hil.wheel_law import WheelReference

from conftest_paths import CONFIGS

finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=200)
@given(finite, finite, finite, finite, finite, finite, finite)
def test_equivalent_control_makes_sdot_zero(th: float, w: float, a: float, rd: float, ad: float, jd: float, e: float) -> None:
    """Eq. 19 (corrected): with u = u_eq, the continuous plant of eq. 17 gives ṡ = 0."""
    k = coefficients(Config().motor)
    c1, c2 = 6.5, 25.0
    ref = WheelReference(th + e, rd, ad, jd)
    de, dde = rd - w, ad - a
    u = equivalent_control(ref, de, dde, k.a1, k.a2, k.a3, k.c, c1, c2)
    jerk = (k.c * u - k.a2 * a - k.a3 * w) / k.a1  # θ‴ from eq. 17
    sdot = (jd - jerk) + c1 * dde + c2 * de
    scale = abs(jd) + k.a2 / k.a1 * (abs(a) + abs(ad)) + k.a3 / k.a1 * (abs(w) + abs(rd)) + 1.0
    assert sdot == pytest.approx(0.0, abs=1e-9 * scale)


@pytest.mark.parametrize("rate_hz", [250.0, 1000.0, 2000.0])
def test_discrete_reaching_law_holds_on_the_nominal_model(rate_hz: float) -> None:
    """s(k+1) = λ·s(k) exactly on the ZOH model: the design equation of the realization."""
    cfg = Config()
    model = nominal_wheel_model(cfg, 1.0 / rate_hz)
    law = SmoothSlidingMode(model, cfg.controller)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(size=3) * [1.0, 10.0, 100.0]
        ref = WheelReference(*(rng.normal(size=4) * [1.0, 10.0, 100.0, 0.0]))
        out = law.voltage(ref, WheelEstimate(*x, 0.0))
        x1 = model.phi @ x + model.gamma * out.voltage_v
        t = model.period_s
        xd1 = (ref.angle_rad + t * ref.rate_rad_s + t * t / 2 * ref.accel_rad_s2, ref.rate_rad_s + t * ref.accel_rad_s2, ref.accel_rad_s2)
        s1 = sliding_surface(xd1[0] - x1[0], xd1[1] - x1[1], xd1[2] - x1[2], 6.5, 25.0)
        assert s1 == pytest.approx(law.lam * out.sliding_s, rel=1e-6, abs=1e-6)
    assert law.lam == pytest.approx(math.exp(-cfg.controller.ssmc.reaching_rate_per_s / rate_hz))


def test_smc_switches_by_sign() -> None:
    cfg = Config()
    model = nominal_wheel_model(cfg)
    smc, ssmc = ConventionalSlidingMode(model, cfg.controller), SmoothSlidingMode(model, cfg.controller)
    est = WheelEstimate(0.0, 0.0, 0.0, 0.0)
    up = smc.voltage(WheelReference(1e-6, 0, 0, 0), est)
    down = smc.voltage(WheelReference(-1e-6, 0, 0, 0), est)
    assert up.voltage_v - down.voltage_v == pytest.approx(2 * cfg.controller.smc.beta_v, rel=1e-3)
    assert abs(ssmc.voltage(WheelReference(1e-6, 0, 0, 0), est).voltage_v) < 1e-3  # smooth: small error, small voltage


@pytest.mark.parametrize("config", ["asr", "paper"])
@pytest.mark.parametrize("rate_hz", [250.0, 500.0, 1000.0, 2000.0])
def test_realized_ssmc_is_stable_and_literal_law_is_not(config: str, rate_hz: float) -> None:
    cfg = load_config_file(CONFIGS / f"{config}.yaml")
    for mismatch in (-0.2, 0.0, 0.2):
        e = closed_loop_eigenvalues(cfg, "ssmc", rate_hz, mismatch)
        assert e.stable, (e.label, e.spectral_radius)
    literal = closed_loop_eigenvalues(cfg, "ssmc-literal", rate_hz)
    ideal = literal_ideal_eigenvalues(cfg, rate_hz)
    assert not literal.stable and literal.spectral_radius > 10
    assert not ideal.stable and ideal.spectral_radius > 10


def test_eigenvalues_contain_the_designed_modes() -> None:
    """λ = e^(−κT) and the zeros of S·(zI − Φ)⁻¹·Γ (≈ e^(T·roots(s²+c1·s+c2))) appear in the loop."""
    cfg = Config()
    t = cfg.controller.period_ns * 1e-9
    eig = closed_loop_eigenvalues(cfg, "ssmc", 1.0 / t).eigenvalues
    model = nominal_wheel_model(cfg)
    # the zeros of S·(zI − Φ)⁻¹·Γ as the finite generalized eigenvalues of its Rosenbrock matrix
    # (ss2zpk goes through the transfer polynomial, whose leading numerator terms vanish: a warning)
    n = model.phi.shape[0]
    system = np.block([[model.phi, model.gamma.reshape(n, 1)], [np.array([[25.0, 6.5, 1.0]]), np.zeros((1, 1))]])
    pencil = np.block([[np.eye(n), np.zeros((n, 1))], [np.zeros((1, n + 1))]])
    values = scipy.linalg.eigvals(system, pencil)
    zeros = values[np.isfinite(values)]
    assert len(zeros) == 2
    assert np.allclose(np.sort_complex(zeros), np.sort_complex(np.exp(t * np.roots([1.0, 6.5, 25.0]))), atol=1e-4)
    for z in list(zeros) + [math.exp(-cfg.controller.ssmc.reaching_rate_per_s * t)]:
        assert np.min(np.abs(eig - z)) < 1e-6


def test_analyze_reports_every_case() -> None:
    labels = [e.label for e in analyze(Config())]
    assert labels[0] == "ssmc" and any("literal" in lab for lab in labels) and any("+20%" in lab for lab in labels)


@pytest.mark.parametrize("rate", [250.0, 500.0, 1000.0, 2000.0])
def test_ssmc_on_the_current_commanded_plant_is_stable_by_construction(rate: float) -> None:
    """Behind a CiA 402 current loop: the s-dynamics' λ and the sampled surface, with ±20 % motor mismatch."""
    from spray_hil.config import resolve_config

    cfg = resolve_config("asr-cia402")
    nominal = closed_loop_eigenvalues(cfg, "ssmc", rate)
    t = 1.0 / rate
    for z in [*np.exp(t * np.roots([1.0, cfg.controller.ssmc.c1, cfg.controller.ssmc.c2])),
              math.exp(-cfg.controller.ssmc.reaching_rate_per_s * t)]:
        # the sampled zeros of S·(zI − Φ)⁻¹·Γ sit on the sampled surface (within 1.2e-4 at 250 Hz)
        assert np.min(np.abs(nominal.eigenvalues - z)) < 2e-4
    for mismatch in (-0.2, 0.2):
        assert closed_loop_eigenvalues(cfg, "ssmc", rate, mismatch).stable


def test_analyze_covers_every_law_of_the_comparison() -> None:
    from spray_hil.config import resolve_config

    by = {e.label: e for e in analyze(resolve_config("asr-cia402"))}
    for label in ("ssmc", "ssmc-paper", "fuzzy", "pid"):
        assert by[label].stable and by[f"{label} (plant +20%)"].stable, label
    assert by["smc (β = 0: its linear part)"].verdict == "marginal"
    assert not by["ssmc-literal"].stable
