"""Outer kinematic layer: from the reference and the estimated pose to desired motor motion.

The paper (§3.1, Fig. 3) turns the desired pose into desired motor angular
displacements by inverse kinematics and lets each wheel's sliding mode loop
drive its angle error to zero. Applied to the pose error, the paper's eqs. 3–9
give each wheel the displacement of the arc that carries the robot onto the
reference. Taken literally (chord √(x_e² + y_e²), turn θ_e) that arc never
removes a lateral offset with the heading already right, and never drives back
when the robot is ahead. spray-hil therefore feeds the same inverse kinematics
with the *navigation angle* (the paper's own term for θ′):

    θ′ = θ_e + atan(y_e / Δ)        (line of sight at look-ahead Δ, clipped)
    arc = x_e / sinc(θ′/2)           (eq. 5 × θ′, along-track, signed)
    (L_left, L_right) = arc ∓ b·θ′   (eqs. 6–7),   e_i = N·L_i / r   (eq. 8)

Each e_i is the motor angle still to travel; it vanishes exactly when the robot
is on the reference point with the reference heading. The rates of the desired
motion come from the reference twist (feed-forward of eq. 10, inverted), so
θd′, θd″, θd‴ are analytic.
"""

from __future__ import annotations

import math

from spray_hil.config import Config
from spray_hil.kinematics import Pose, arc_wheel_displacements, sinc, tracking_error_of
from spray_hil.trajectories import ReferenceSample


class Guidance:
    """Per-wheel motor-angle errors and reference motor motion (all floats, no allocation-heavy work)."""

    def __init__(self, cfg: Config) -> None:
        self._b = cfg.robot.half_track_m
        self._k = cfg.drive.gear_ratio / cfg.robot.wheel_radius_m  # motor rad per metre of wheel travel
        self._lookahead = cfg.controller.guidance.lookahead_m
        self._max_nav = cfg.controller.guidance.max_navigation_angle_rad

    def navigation(self, ref: ReferenceSample, pose: Pose) -> tuple[float, float, float, float, float]:
        """(e_left, e_right) motor angles to go, and the pose error (x_e, y_e, θ_e)."""
        return navigation_of(
            ref.x_m, ref.y_m, ref.theta_rad, pose.x_m, pose.y_m, pose.theta_rad, self._k, self._b, self._lookahead, self._max_nav
        )

    def motor_feedforward(self, ref: ReferenceSample) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """((θ′, θ″, θ‴) left, (θ′, θ″, θ‴) right) of the motors for the reference twist."""
        rl, al, jl, rr, ar, jr = feedforward_of(
            ref.v_m_s, ref.omega_rad_s, ref.dv_m_s2, ref.domega_rad_s2, ref.ddv_m_s3, ref.ddomega_rad_s3, self._k, self._b
        )
        return (rl, al, jl), (rr, ar, jr)

    @property
    def parameters(self) -> tuple[float, float, float, float]:
        """(motor rad per metre, half track, look-ahead, max navigation angle): the arguments of the float functions."""
        return self._k, self._b, self._lookahead, self._max_nav


# Plain-float forms of the two methods: Guidance and the compiled offline loop
# (spray_hil/offline_kernel.py) call the same code.


def navigation_of(
    ref_x_m: float, ref_y_m: float, ref_theta_rad: float, x_m: float, y_m: float, theta_rad: float,
    motor_rad_per_m: float, half_track_m: float, lookahead_m: float, max_navigation_rad: float,
) -> tuple[float, float, float, float, float]:
    """(e_left, e_right, x_e, y_e, θ_e) of :meth:`Guidance.navigation`."""
    xe, ye, the = tracking_error_of(ref_x_m, ref_y_m, ref_theta_rad, x_m, y_m, theta_rad)
    nav = the + math.atan(ye / lookahead_m)
    nav = min(max(nav, -max_navigation_rad), max_navigation_rad)
    arc = xe / sinc(0.5 * nav)
    left, right = arc_wheel_displacements(arc, nav, half_track_m)
    return motor_rad_per_m * left, motor_rad_per_m * right, xe, ye, the


def feedforward_of(
    v: float, w: float, dv: float, dw: float, ddv: float, ddw: float, motor_rad_per_m: float, half_track_m: float
) -> tuple[float, float, float, float, float, float]:
    """(θ′, θ″, θ‴) of the left motor, then of the right one, for the reference twist and its derivatives."""
    k, b = motor_rad_per_m, half_track_m
    return k * (v - b * w), k * (dv - b * dw), k * (ddv - b * ddw), k * (v + b * w), k * (dv + b * dw), k * (ddv + b * ddw)
