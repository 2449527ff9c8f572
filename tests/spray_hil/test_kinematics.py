"""Kinematics: one sign convention (REP 103), FK undoes IK, symmetry, the straight-line limit."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.kinematics import (
    Pose,
    body_to_wheel_rates,
    forward_kinematics,
    inverse_kinematics,
    odometry_step,
    sinc,
    tracking_error,
    unicycle_rates,
    wheel_to_motor_angles,
    wrap_angle,
)

R, B = 0.05, 0.2
arc = st.floats(-2.0, 2.0, allow_nan=False)
turn = st.floats(-3.0, 3.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def test_positive_turn_is_left_and_right_wheel_travels_further() -> None:
    left, right = inverse_kinematics(1.0, 0.2, 0.4, B)
    assert right > left  # CCW = left turn: the outer (right) wheel travels further
    v, w = forward_kinematics(1.0, 2.0, R, B)
    assert w > 0  # right wheel faster → CCW yaw rate


def test_eq10_numbers() -> None:
    v, w = forward_kinematics(10.0, 10.0, R, B)
    assert v == pytest.approx(0.5) and w == pytest.approx(0.0)
    v, w = forward_kinematics(-4.0, 4.0, R, B)
    assert v == pytest.approx(0.0) and w == pytest.approx(4.0 * R / B)


@settings(max_examples=300)
@given(arc, turn, st.floats(-10, 10), st.floats(-10, 10), angle)
def test_forward_kinematics_undoes_inverse_kinematics(ds: float, dth: float, x0: float, y0: float, th0: float) -> None:
    """Drive the IK's wheel displacements through odometry: the robot lands on the target."""
    start = Pose(x0, y0, th0)
    # a target reachable by one arc of length ds and turn dth
    chord = ds * sinc(dth / 2)
    target = Pose(x0 + chord * math.cos(th0 + dth / 2), y0 + chord * math.sin(th0 + dth / 2), th0 + dth)
    xl, yl, tl = tracking_error(target, start)
    left, right = inverse_kinematics(xl, yl, dth, B)
    end = odometry_step(start, left / R, right / R, R, B)
    assert end.x_m == pytest.approx(target.x_m, abs=1e-9)
    assert end.y_m == pytest.approx(target.y_m, abs=1e-9)
    assert wrap_angle(end.theta_rad - target.theta_rad) == pytest.approx(0.0, abs=1e-9)
    assert tl == pytest.approx(wrap_angle(dth), abs=1e-9)


@given(st.floats(-5, 5), st.floats(-5, 5))
def test_body_twist_round_trip(v: float, w: float) -> None:
    wl, wr = body_to_wheel_rates(v, w, R, B)
    v2, w2 = forward_kinematics(wl, wr, R, B)
    assert v2 == pytest.approx(v, abs=1e-9) and w2 == pytest.approx(w, abs=1e-9)


@given(st.floats(0.01, 3), st.floats(-1, 1), turn)
def test_left_right_mirror_symmetry(x: float, y: float, th: float) -> None:
    """Mirroring the target across the robot's x axis swaps the wheels."""
    l1, r1 = inverse_kinematics(x, y, th, B)
    l2, r2 = inverse_kinematics(x, -y, -th, B)
    assert l1 == pytest.approx(r2, abs=1e-12) and r1 == pytest.approx(l2, abs=1e-12)


@given(st.floats(0.01, 3.0), st.floats(-1e-3, 1e-3))
def test_straight_line_limit_is_continuous(d: float, th: float) -> None:
    """Eq. 5 at θ' → 0: the displacement tends to the chord, with no jump at 0."""
    left, right = inverse_kinematics(d, 0.0, th, B)
    assert 0.5 * (left + right) == pytest.approx(d, rel=1e-6)
    l0, r0 = inverse_kinematics(d, 0.0, 0.0, B)
    assert l0 == r0 == pytest.approx(d)
    assert abs(left - l0) <= B * abs(th) + d * 1e-6


def test_sinc_is_smooth_across_its_branch() -> None:
    for x in (9.99e-5, 1e-4, 1.0001e-4):
        assert sinc(x) == pytest.approx(math.sin(x) / x, rel=1e-15)
    assert sinc(0.0) == 1.0


def test_motor_angles_include_gearbox() -> None:
    ml, mr = wheel_to_motor_angles(0.05 * 2 * math.pi, 0.0, R, 33.0)
    assert ml == pytest.approx(33 * 2 * math.pi) and mr == 0.0


@given(angle, st.floats(-3, 3), st.floats(-3, 3))
def test_unicycle_and_tracking_error(th: float, v: float, w: float) -> None:
    dx, dy, dth = unicycle_rates(th, v, w)
    assert math.hypot(dx, dy) == pytest.approx(abs(v), abs=1e-12) and dth == w
    ref = Pose(1.0 + math.cos(th), 2.0 + math.sin(th), th + 0.3)
    xe, ye, te = tracking_error(ref, Pose(1.0, 2.0, th))
    assert (xe, ye) == (pytest.approx(1.0), pytest.approx(0.0, abs=1e-12))
    assert te == pytest.approx(0.3)
