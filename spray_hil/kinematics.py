"""Kinematics of the differential-drive robot (paper §2, §3.1, §3.2).

Sign convention (docs/design.md §3.5), used everywhere in spray-hil: ROS REP 103 —
x forward, y left, z up, angles counter-clockwise positive. Wheel index 0 is the
LEFT wheel, 1 the RIGHT wheel. With that convention a positive turn (θ' > 0,
CCW, a left turn) makes the right wheel travel further than the left one:

    L_left  = θ'·(ρ − b)        (eq. 6)
    L_right = θ'·(ρ + b)        (eq. 7)

and eq. 10 reads  v = r·(φ̇L + φ̇R)/2,  ω = r·(φ̇R − φ̇L)/(2b).  The paper states
the opposite turning direction in §3.1 and prints eq. 10 with wheel 1 as the
right wheel; both are the same physics under this convention.

Eq. 5, ρ = (d/2)/sin(θ'/2), divides by zero on a straight line (θ' → 0). The arc
length ρ·θ' = d/sinc(θ'/2) is smooth through θ' = 0, so we never form ρ itself
(docs/design.md §3.6): the straight-line limit is the value of the same expression.

Everything here works on plain floats: these functions run every control period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True, init=False)
class Pose:
    """Planar pose in the world frame: metres, metres, radians (CCW)."""

    x_m: float
    y_m: float
    theta_rad: float

    def __init__(self, x_m: float, y_m: float, theta_rad: float) -> None:
        # built several times per control cycle: set the slots directly, the generated
        # frozen __init__ goes through object.__setattr__ per field at twice the cost
        _set_x(self, x_m)
        _set_y(self, y_m)
        _set_theta(self, theta_rad)


_set_x, _set_y, _set_theta = (Pose.__dict__[name].__set__ for name in ("x_m", "y_m", "theta_rad"))


def wrap_angle(angle_rad: float) -> float:
    """Wrap to [-π, π)."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def sinc(x: float) -> float:
    """sin(x)/x, continuous at 0 (the series and the quotient agree to machine precision there)."""
    if abs(x) < 1e-4:
        x2 = x * x
        return 1.0 - x2 / 6.0 + x2 * x2 / 120.0
    return math.sin(x) / x


def unicycle_rates(theta_rad: float, v_m_s: float, omega_rad_s: float) -> tuple[float, float, float]:
    """Eq. 1: (ẋ, ẏ, θ̇) of the unicycle for linear speed v and yaw rate ω."""
    return v_m_s * math.cos(theta_rad), v_m_s * math.sin(theta_rad), omega_rad_s


def tracking_error(reference: Pose, actual: Pose) -> tuple[float, float, float]:
    """Eq. 2: the reference pose expressed in the robot frame (x_e, y_e, θ_e), θ_e wrapped."""
    return tracking_error_of(reference.x_m, reference.y_m, reference.theta_rad, actual.x_m, actual.y_m, actual.theta_rad)


def tracking_error_of(
    ref_x_m: float, ref_y_m: float, ref_theta_rad: float, x_m: float, y_m: float, theta_rad: float
) -> tuple[float, float, float]:
    """:func:`tracking_error` on plain floats (the controller calls it every period)."""
    dx = ref_x_m - x_m
    dy = ref_y_m - y_m
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(ref_theta_rad - theta_rad)


def to_local(reference: Pose, frame: Pose) -> tuple[float, float, float]:
    """Eqs. 3–4: ζ' = R(θ_c)·(ζ_r − ζ_c), the reference seen from the local frame of ``frame``."""
    return tracking_error(reference, frame)


def arc_wheel_displacements(arc_length_m: float, turn_rad: float, half_track_m: float) -> tuple[float, float]:
    """Eqs. 6–7 in terms of the arc length ρ·θ' of the axle midpoint: (L_left, L_right)."""
    return arc_length_m - half_track_m * turn_rad, arc_length_m + half_track_m * turn_rad


def inverse_kinematics(
    x_local_m: float, y_local_m: float, turn_rad: float, half_track_m: float
) -> tuple[float, float]:
    """Eqs. 5–7: wheel displacements (L_left, L_right) for the arc to a local target.

    The chord is d = √(x'² + y'²) and the heading change is θ'; by eq. 5 the arc
    length is ρ·θ' = (d/2)·θ'/sin(θ'/2) = d / sinc(θ'/2), which at θ' = 0 is the
    paper's straight-line limit d. The sign of x' selects driving forward or back.
    """
    chord = math.hypot(x_local_m, y_local_m)
    arc = math.copysign(chord, x_local_m) / sinc(0.5 * turn_rad)
    return arc_wheel_displacements(arc, turn_rad, half_track_m)


def wheel_to_motor_angles(
    left_m: float, right_m: float, wheel_radius_m: float, gear_ratio: float
) -> tuple[float, float]:
    """Eq. 8 with the gearbox (docs/design.md §3.4): θ_motor = N·L/r."""
    k = gear_ratio / wheel_radius_m
    return k * left_m, k * right_m


def forward_kinematics(
    left_wheel_rad_s: float, right_wheel_rad_s: float, wheel_radius_m: float, half_track_m: float
) -> tuple[float, float]:
    """Eq. 10 (REP 103): (v, ω) from the wheel angular speeds."""
    v = 0.5 * wheel_radius_m * (left_wheel_rad_s + right_wheel_rad_s)
    w = 0.5 * wheel_radius_m * (right_wheel_rad_s - left_wheel_rad_s) / half_track_m
    return v, w


def body_to_wheel_rates(
    v_m_s: float, omega_rad_s: float, wheel_radius_m: float, half_track_m: float
) -> tuple[float, float]:
    """Inverse of eq. 10: (φ̇L, φ̇R) for a body twist (v, ω)."""
    return (v_m_s - half_track_m * omega_rad_s) / wheel_radius_m, (
        v_m_s + half_track_m * omega_rad_s
    ) / wheel_radius_m


def odometry_increment(
    x_m: float, y_m: float, theta_rad: float, d_left_wheel_rad: float, d_right_wheel_rad: float,
    wheel_radius_m: float, half_track_m: float,
) -> tuple[float, float, float]:
    """:func:`odometry_step` on plain floats: the new (x, y, θ) (the plant's inner loop uses it)."""
    ds = 0.5 * wheel_radius_m * (d_left_wheel_rad + d_right_wheel_rad)
    dth = 0.5 * wheel_radius_m * (d_right_wheel_rad - d_left_wheel_rad) / half_track_m
    chord = ds * sinc(0.5 * dth)
    mid = theta_rad + 0.5 * dth
    return x_m + chord * math.cos(mid), y_m + chord * math.sin(mid), theta_rad + dth


def odometry_step(
    pose: Pose, d_left_wheel_rad: float, d_right_wheel_rad: float, wheel_radius_m: float, half_track_m: float
) -> Pose:
    """Integrate eq. 1 exactly over wheel increments, assuming a constant-curvature arc.

    This is forward kinematics of the displacement (eq. 10): the arc of length Δs
    with heading change Δθ has chord Δs·sinc(Δθ/2) along θ + Δθ/2 — the exact
    inverse of :func:`inverse_kinematics`.
    """
    return Pose(*odometry_increment(
        pose.x_m, pose.y_m, pose.theta_rad, d_left_wheel_rad, d_right_wheel_rad, wheel_radius_m, half_track_m
    ))
