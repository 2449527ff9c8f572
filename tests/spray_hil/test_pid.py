"""PID baseline: sign, rest, anti-windup, state round trip, pole placement, one closed-loop run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spray_hil.analysis import closed_loop_eigenvalues
from spray_hil.config import load_builtin_config, Config, ControllerConfig, PidConfig, with_overrides
from spray_hil.controller import nominal_wheel_model
from spray_hil.errors import ConfigError
from spray_hil.observer import WheelEstimate, WheelModel
from spray_hil.pid import (
    PidController,
    matched_pid_gains,
    model_feedforward,
    pid_gains_for_bandwidth,
    reduced_model,
    surface_bandwidth,
)
from spray_hil.simulator import simulate
from spray_hil.wheel_law import WheelReference

REST = WheelEstimate(0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def model() -> WheelModel:
    return nominal_wheel_model(Config())


def make(model: WheelModel, **pid: float | bool) -> PidController:
    return PidController(model, ControllerConfig(kind="pid", pid=PidConfig(**pid)))


def test_positive_error_gives_positive_voltage(model: WheelModel) -> None:
    law = make(model, kp_v_per_rad=0.5, ki_v_per_rad_s=0.2, kd_v_s_per_rad=0.05)
    assert law.voltage(WheelReference(1.0, 0.0, 0.0, 0.0), REST).voltage_v == pytest.approx(0.5, rel=1e-12)
    law.reset()
    # a pure rate error also pushes forward, through the (filtered) derivative
    assert law.voltage(WheelReference(0.0, 10.0, 0.0, 0.0), REST).voltage_v > 0.0
    law.reset()
    assert law.voltage(WheelReference(-1.0, 0.0, 0.0, 0.0), REST).voltage_v < 0.0


def test_zero_error_zero_rate_gives_zero(model: WheelModel) -> None:
    law = make(model, kp_v_per_rad=2.0, ki_v_per_rad_s=5.0, kd_v_s_per_rad=0.3)
    est = WheelEstimate(12.3, 0.0, 0.0, 0.7)
    for _ in range(50):
        out = law.voltage(WheelReference(12.3, 0.0, 0.0, 0.0), est)
        law.applied(out.voltage_v)
        assert out.voltage_v == 0.0
    assert law.get_state() == (0.0, 0.0)


def test_integral_removes_steady_offset_without_saturation(model: WheelModel) -> None:
    law = make(model, kp_v_per_rad=1.0, ki_v_per_rad_s=2.0, kd_v_s_per_rad=0.0)
    ref = WheelReference(0.1, 0.0, 0.0, 0.0)
    for _ in range(1000):  # 1 s at 1 kHz
        law.applied(law.voltage(ref, REST).voltage_v)
    assert law.get_state()[0] == pytest.approx(2.0 * 0.1 * 1.0, rel=1e-9)


def test_anti_windup_freezes_integrator_under_saturation(model: WheelModel) -> None:
    law = make(model, kp_v_per_rad=1.0, ki_v_per_rad_s=10.0, kd_v_s_per_rad=0.0)
    ref, limit = WheelReference(100.0, 0.0, 0.0, 0.0), 24.0
    for _ in range(2000):
        raw = law.voltage(ref, REST).voltage_v
        law.applied(max(-limit, min(limit, raw)))
    assert raw > limit  # it really was saturated
    assert law.get_state()[0] == 0.0  # no wind-up at all
    # an error that drives the output back out of saturation is still integrated
    before = law.get_state()[0]
    raw = law.voltage(WheelReference(-1.0, 0.0, 0.0, 0.0), REST).voltage_v
    law.applied(raw)
    assert law.get_state()[0] < before
    # the unclamped reference: the same run without saturation winds up
    free = make(model, kp_v_per_rad=1.0, ki_v_per_rad_s=10.0, kd_v_s_per_rad=0.0)
    for _ in range(2000):
        free.applied(free.voltage(ref, REST).voltage_v)
    assert free.get_state()[0] > 1000.0


def test_state_round_trip_reproduces_outputs(model: WheelModel) -> None:
    a = make(model, kp_v_per_rad=0.7, ki_v_per_rad_s=3.0, kd_v_s_per_rad=0.04, derivative_filter_hz=30.0)
    rng = np.random.default_rng(3)
    refs = [WheelReference(*rng.normal(size=4)) for _ in range(40)]
    ests = [WheelEstimate(*rng.normal(size=4)) for _ in range(40)]
    for r, e in zip(refs[:20], ests[:20]):
        a.applied(a.voltage(r, e).voltage_v)
    state = a.get_state()
    assert len(state) == 2 and all(v != 0.0 for v in state)
    b = make(model, kp_v_per_rad=0.7, ki_v_per_rad_s=3.0, kd_v_s_per_rad=0.04, derivative_filter_hz=30.0)
    b.set_state(state)
    for r, e in zip(refs[20:], ests[20:]):
        ua, ub = a.voltage(r, e).voltage_v, b.voltage(r, e).voltage_v
        assert ua == ub
        a.applied(ua)
        b.applied(ub)
    a.reset()
    assert a.get_state() == (0.0, 0.0)
    with pytest.raises(ValueError, match="expected 2 values"):
        a.set_state((1.0,))


def test_feedforward_is_off_by_default_and_inverts_the_model_when_on(model: WheelModel) -> None:
    ref = WheelReference(0.0, 100.0, 50.0, 10.0)
    moving = WheelEstimate(0.0, 100.0, 50.0, 0.0)  # on the reference: only feed-forward can act
    assert make(model).voltage(ref, moving).voltage_v == 0.0
    law = make(model)
    law.feedforward = True
    k = model.coeffs
    assert law.voltage(ref, moving).voltage_v == pytest.approx((k.a3 * 100.0 + k.a2 * 50.0 + k.a1 * 10.0) / k.c, rel=1e-12)
    assert model_feedforward(model, ref) == pytest.approx(100.0 / k.no_load_speed_per_volt, rel=0.05)


@pytest.mark.parametrize("omega_n,zeta,p3_factor", [(5.0, 0.65, 12.0), (3.0, 1.0, 20.0), (8.0, 0.4, 9.0)])
def test_pole_placement_on_reduced_model(model: WheelModel, omega_n: float, zeta: float, p3_factor: float) -> None:
    kp, ki, kd = pid_gains_for_bandwidth(model, omega_n, zeta, p3_factor)
    gain, tau = reduced_model(model)
    # τs³ + (1 + K·kd)s² + K·kp·s + K·ki: the PID around K/(s(τs + 1))
    closed = np.array([tau, 1.0 + gain * kd, gain * kp, gain * ki]) / tau
    wanted = np.polymul([1.0, 2.0 * zeta * omega_n, omega_n**2], [1.0, p3_factor * omega_n])
    np.testing.assert_allclose(closed, wanted, rtol=1e-12)
    # and the roots themselves (a double root at ζ = 1 is only found to ~√eps)
    got, want = np.sort_complex(np.roots(closed)), np.sort_complex(np.roots(wanted))
    np.testing.assert_allclose(got, want, atol=1e-6 * omega_n)
    # the dropped electrical pole barely moves the dominant pair of the full third-order plant
    k = model.coeffs
    full = np.roots(np.polyadd([k.a1, k.a2, k.a3, 0.0, 0.0], [k.c * kd, k.c * kp, k.c * ki]))
    pair = -zeta * omega_n + 1j * omega_n * math.sqrt(max(0.0, 1.0 - zeta * zeta))
    assert np.min(np.abs(full - pair)) < 0.01 * omega_n


def test_reduced_model_constants(model: WheelModel) -> None:
    gain, tau = reduced_model(model)
    assert gain == pytest.approx(14.89, rel=1e-3)  # C/A3, docs/design.md §2
    k = model.coeffs
    assert tau == pytest.approx(k.a2 / k.a3)
    assert min(np.abs(k.poles()[1:])) == pytest.approx(1.0 / tau, rel=0.01)  # the mechanical pole


def test_pole_placement_rejects_bad_input(model: WheelModel) -> None:
    with pytest.raises(ConfigError, match="p3_factor >="):
        pid_gains_for_bandwidth(model, 5.0, 0.65, 1.0)  # slower than the plant's own mechanical pole
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match="omega_n"):
            pid_gains_for_bandwidth(model, bad, 0.65, 12.0)


@pytest.mark.parametrize("name", ["paper", "asr"])
def test_matched_gains_appear_in_the_sampled_loop(name: str) -> None:
    """The code's own linearized loop (observer, delay, D-filter) has the SSMC surface's dominant poles."""
    cfg = load_builtin_config(name).with_law("ssmc-paper")  # rule 1 matches the paper's surface (docs/tuning.md §2)
    kp, ki, kd = matched_pid_gains(nominal_wheel_model(cfg), cfg.controller)
    tuned = with_overrides(cfg, {"controller": {"kind": "pid", "pid": {"kp_v_per_rad": kp, "ki_v_per_rad_s": ki, "kd_v_s_per_rad": kd}}})
    eig = closed_loop_eigenvalues(tuned, "pid", cfg.controller.rate_hz)
    assert eig.stable
    omega_n, zeta = surface_bandwidth(cfg.controller.ssmc)
    t = 1.0 / cfg.controller.rate_hz
    pair = np.exp(t * omega_n * (-zeta + 1j * math.sqrt(1.0 - zeta * zeta)))
    s_plane = np.log(eig.eigenvalues[np.argmin(np.abs(eig.eigenvalues - pair))]) / t
    assert abs(s_plane - np.log(pair) / t) < 0.02 * omega_n


def test_closed_loop_straight_line_paper() -> None:
    cfg = load_builtin_config("paper").with_controller("pid")
    res = simulate(cfg, "straight", duration_s=3.0)
    path = res.trace.path_error_m
    assert path[0] == pytest.approx(1.0, abs=1e-6)  # starts 1 m off the line y = 1
    assert path[-1] < 0.05 * path[0]
    assert np.all(np.isfinite(res.trace.voltage_v))
