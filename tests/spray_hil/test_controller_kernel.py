"""The compiled controller cycle: the same ControlOutputs as TrackingController, bit for bit."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spray_hil.config import Config, ScenarioName, load_builtin_config
from spray_hil.controller import ControlOutput, DriveOutput, TrackingController
from spray_hil.controller_kernel import (
    FLAT_FAULT,
    FLAT_NONFINITE,
    CompiledController,
    compiled_controller_cycle,
    flat_output,
    flat_step,
    make_controller,
    output_of_flat,
)
from spray_hil.kinematics import Pose
from spray_hil.trajectories import make_trajectory

SCENARIOS: tuple[ScenarioName, ...] = ("straight", "circle", "curve", "rows")
KINDS = ("ssmc", "smc", "pid", "fuzzy")
needs_numba = pytest.mark.skipif(compiled_controller_cycle() is None, reason="numba is not installed: the compiled cycle is optional")


def with_kind(cfg: Config, kind: str) -> Config:
    return cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"kind": kind})})


def leaves(out: ControlOutput) -> list[Any]:
    """Every value a ControlOutput carries, in order (floats as their bit patterns, so NaN == NaN)."""
    values: list[Any] = [*out.voltage_v, out.pose.x_m, out.pose.y_m, out.pose.theta_rad, *out.pose_error]
    r = out.reference
    values += [r.t_s, r.x_m, r.y_m, r.theta_rad, r.v_m_s, r.omega_rad_s, r.dv_m_s2, r.domega_rad_s2, r.ddv_m_s3, r.ddomega_rad_s3]
    for w in (out.left, out.right):
        e = w.estimate
        values += [e.angle_rad, e.speed_rad_s, e.accel_rad_s2, e.disturbance_v, w.desired_angle_rad, w.error_rad,
                   w.error_rate_rad_s, w.error_accel_rad_s2, w.sliding_s, w.voltage_v, w.unsaturated_v]
    for v in values:
        assert type(v) is float, f"{v!r} is a {type(v).__name__}, not a Python float"
    return [struct.pack("<d", v) for v in values] + [out.saturated, out.fault]


def assert_same(a: ControlOutput, b: ControlOutput, where: str) -> None:
    assert leaves(a) == leaves(b), where
    if not a.fault:  # (a non-finite output carries NaNs, which == never equals)
        assert a == b, where  # and the dataclasses' own ==, field for field


# one step per cycle: count increments, a lost feedback (c == 9), what the drives did, before the
# step now and then a reset (at counts and maybe a pose of their own) or a hold_zero (``before``), and
# the sample's time after the grid and the next SYNC's expected one (``late_ns``, ``next_late_ns``: mostly
# on it, sometimes off by up to beyond the table)
RESET, HOLD_ZERO = 37, 23
_drive = st.sampled_from(list(DriveOutput))
EVENTS = st.lists(
    st.tuples(st.integers(-8, 60), st.integers(-8, 60), st.integers(0, 9), st.none() | st.tuples(_drive, _drive),
              st.integers(0, 40), st.just(0) | st.integers(-300_000, 4_500_000), st.just(0) | st.integers(-300_000, 2_500_000)),
    min_size=200, max_size=300,
)


def run_both(cfg: Config, scenario: ScenarioName, events: list[tuple[Any, ...]]) -> dict[str, int]:
    """Both controllers through the same cycles; returns how many compared equal, and of them how
    many saturated, had lost feedback, a HELD or an OFF drive output, followed a reset."""
    traj = make_trajectory(scenario, cfg.scenario)
    py, jit = TrackingController(cfg, traj, traj.initial_pose), CompiledController(cfg, traj, traj.initial_pose)
    counts = [12_345, -6_789]
    py.reset((counts[0], counts[1]))
    jit.reset((counts[0], counts[1]))
    period = cfg.controller.period_ns
    k = compared = 0
    seen = dict.fromkeys(("saturated", "lost", "held", "off", "reset", "hold_zero", "late"), 0)
    for i, (a, b, c, drive, before, late, ahead) in enumerate(events):
        where = f"event {i} at cycle {k}"
        if before == RESET:
            counts = [counts[0] - 977 * a, counts[1] + 1013 * b]
            pose = Pose(0.1 * (a % 7), -0.05 * (b % 5), 0.3) if c % 2 else None
            py.reset((counts[0], counts[1]), pose)
            jit.reset((counts[0], counts[1]), pose)
            seen["reset"] += 1
        elif before == HOLD_ZERO:
            py.hold_zero()
            jit.hold_zero()
            seen["hold_zero"] += 1
        counts[0] += a
        counts[1] += b
        fb = None if c == 9 else (counts[0], counts[1])  # one step in ten loses its feedback
        try:
            out_py = py.step(k * period, fb, drive, late, ahead)
        except ValueError as exc:  # a lost feedback on the first cycle after a reset
            with pytest.raises(ValueError, match=str(exc)):
                jit.step(k * period, fb, drive, late, ahead)
            continue
        assert_same(out_py, jit.step(k * period, fb, drive, late, ahead), where)
        assert py.pose == jit.pose, where
        compared += 1
        k += 1
        seen["saturated"] += out_py.saturated
        seen["lost"] += fb is None
        seen["held"] += drive is not None and DriveOutput.HELD in drive
        seen["off"] += drive is not None and DriveOutput.OFF in drive
        seen["late"] += fb is not None and late != 0
    return {"compared": compared, **seen}


@needs_numba
@pytest.mark.parametrize("config", ["asr", "paper"])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("scenario", SCENARIOS)
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(events=EVENTS)
def test_compiled_controller_equals_the_python_controller(
    config: str, kind: str, scenario: ScenarioName, events: list[tuple[Any, ...]]
) -> None:
    cfg = with_kind(load_builtin_config(config), kind)
    assert run_both(cfg, scenario, events)["compared"] >= 100


@needs_numba
@pytest.mark.parametrize("kind", KINDS)
def test_a_long_run_saturates_coasts_and_holds_like_the_python_controller(kind: str) -> None:
    """600 cycles of a fixed, varied sequence: saturation, lost feedbacks (single and six in a row), HELD and
    OFF outputs, a hold_zero, a reset, samples off the grid (a typical offset, jitter, late SYNCs)."""
    events: list[tuple[Any, ...]] = []
    for k in range(600):
        drive = None if k % 3 else ((DriveOutput.HELD, DriveOutput.LATCHED) if k % 7 else (DriveOutput.OFF, DriveOutput.OFF))
        lost = 9 if k % 11 == 5 or 200 <= k < 206 else 0  # single losses, and a gap of six (its own gain)
        jump = 900 if 100 <= k < 110 else 0  # the left wheel slips far ahead: every law saturates
        before = HOLD_ZERO if k == 300 else RESET if k == 450 else 0
        late = 150_000 + (k * 7919) % 90_000 + (1_300_000 if k % 17 == 3 else 0)  # 500 Hz: 0.65 periods late
        ahead = 150_000 + (k * 104729) % 70_000 + (900_000 if k % 19 == 4 else 0)
        events.append((30 + (k * 7919) % 23 + jump, 25 + (k * 104729) % 37, lost, drive, before, late, ahead))
    cfg = with_kind(load_builtin_config("asr"), kind)
    seen = run_both(cfg, "curve", events)
    assert seen["compared"] == 600
    assert seen["saturated"] > 0 and seen["lost"] > 0 and seen["held"] > 0 and seen["off"] > 0, seen
    assert seen["reset"] == seen["hold_zero"] == 1 and seen["late"] > 500


def _bits(values: list[float]) -> list[bytes]:
    assert all(type(v) is float for v in values)
    return [struct.pack("<d", v) for v in values]


@needs_numba
@pytest.mark.parametrize("kind", KINDS)
def test_the_flat_step_is_the_step_as_numbers(kind: str) -> None:
    """The loop's flat step (compiled: step_flat; Python: its step flattened) carries every number of the
    ControlOutput, and output_of_flat builds that ControlOutput back, bit for bit; lost feedback and
    HELD/OFF drives included."""
    cfg = with_kind(load_builtin_config("asr"), kind)
    traj = make_trajectory("curve", cfg.scenario)
    ref, jit, py = (TrackingController(cfg, traj, traj.initial_pose), CompiledController(cfg, traj, traj.initial_pose),
                    TrackingController(cfg, traj, traj.initial_pose))
    jit_flat, py_flat = flat_step(jit), flat_step(py)
    assert jit_flat == jit.step_flat  # the compiled one's own, no wrapper
    for c in (ref, jit, py):
        c.reset((100, -50))
    for k in range(300):
        counts = None if k % 13 == 7 else (100 + 31 * k, -50 + 27 * k)
        drive = None if k % 4 else (DriveOutput.HELD, DriveOutput.LATCHED) if k % 8 else (DriveOutput.OFF, DriveOutput.LATCHED)
        out = ref.step(k * cfg.controller.period_ns, counts, drive)
        a, b = jit_flat(k * cfg.controller.period_ns, counts, drive), py_flat(k * cfg.controller.period_ns, counts, drive)
        assert _bits(a) == _bits(b) == _bits(flat_output(out)), k
        assert_same(output_of_flat(a), out, f"cycle {k}")
        assert len(a) == 42 and a[FLAT_NONFINITE] == 0.0


@needs_numba
def test_a_non_finite_output_is_the_same_fault_and_zero_volts() -> None:
    cfg = load_builtin_config("asr")
    traj = make_trajectory("straight", cfg.scenario)
    py, jit = TrackingController(cfg, traj, traj.initial_pose), CompiledController(cfg, traj, traj.initial_pose)
    nan_pose = Pose(math.nan, 0.0, 0.0)
    for c in (py, jit):
        c.reset((0, 0), nan_pose)
    a, b = py.step(0, (0, 0)), jit.step(0, (0, 0))
    assert a.fault == b.fault == FLAT_FAULT == "non-finite control output"
    assert flat_output(a)[FLAT_NONFINITE] == 1.0 and output_of_flat(flat_output(a)).fault == FLAT_FAULT
    assert a.voltage_v == b.voltage_v == (0.0, 0.0)
    assert_same(a, b, "non-finite")


@needs_numba
def test_the_first_cycle_needs_counts() -> None:
    cfg = load_builtin_config("asr")
    traj = make_trajectory("straight", cfg.scenario)
    with pytest.raises(ValueError, match="the first cycle needs encoder counts"):
        CompiledController(cfg, traj, traj.initial_pose).step(0, None)


def test_make_controller_compiles_what_the_kernel_covers_and_leaves_the_rest_to_python() -> None:
    cfg = load_builtin_config("asr")
    traj = make_trajectory("straight", cfg.scenario)
    numba = compiled_controller_cycle() is not None
    assert isinstance(make_controller(cfg, traj, traj.initial_pose), CompiledController if numba else TrackingController)
    assert type(make_controller(cfg, traj, traj.initial_pose, compiled=False)) is TrackingController
    literal = with_kind(cfg, "ssmc-literal")
    assert type(make_controller(literal, traj, traj.initial_pose)) is TrackingController
    cst = load_builtin_config("asr-cia402")
    assert cst.drive.command == "current"
    assert type(make_controller(cst, make_trajectory("straight", cst.scenario), traj.initial_pose)) is TrackingController
    with pytest.raises(ValueError, match="no compiled cycle for 'ssmc-literal'"):
        make_controller(literal, traj, traj.initial_pose, compiled=True)


@needs_numba
def test_counts_and_time_are_taken_as_python_takes_them_not_truncated() -> None:
    """A fractional count (or time) is used as the Python controller uses it, not cut to an integer."""
    cfg = load_builtin_config("asr")
    traj = make_trajectory("circle", cfg.scenario)
    py, jit = TrackingController(cfg, traj, traj.initial_pose), CompiledController(cfg, traj, traj.initial_pose)
    whole = CompiledController(cfg, traj, traj.initial_pose)
    for t_ns, counts in ((0, (5, 7)), (1_000_000.5, (5.75, 7)), (2_000_000, (40, 2**40))):
        out = jit.step(t_ns, counts)  # type: ignore[arg-type]
        assert_same(py.step(t_ns, counts), out, f"t {t_ns}, counts {counts}")  # type: ignore[arg-type]
        cut = whole.step(int(t_ns), (int(counts[0]), int(counts[1])))
        if t_ns == 1_000_000.5:
            assert cut.left.estimate != out.left.estimate  # the fraction was not dropped
