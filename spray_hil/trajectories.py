"""Reference trajectories with analytic derivatives (docs/design.md §4).

A reference gives, at time t, the pose and the body twist with its first two
derivatives: the smooth sliding surface needs θd′, θd″ and θd‴ of the motor
angles (docs/design.md §3.1), which are linear in (v, ω), (v̇, ω̇), (v̈, ω̈).

Scenarios
---------
straight  the paper's §4.1: line y = 1 travelled in +x at constant speed,
          starting at x = 0; robot at P(0) = [0, 0, π/3].
circle    the paper's §4.2: x² + y² = R² counter-clockwise from (R, 0);
          robot at P(0) = [0.5, 0, π/12].
curve     the paper's comparison curve "r(t) = −2t − 2.5·sin(0.5πt)" read as the
          planar curve y = −(2u + 2.5·sin(0.5πu)), u = x − 2, traversed with
          u = k·t (k = ``curve_time_scale``): it starts at the robot's P(0) = [2, 0,
          −π/3] with a heading of atan(−5.93) ≈ −80°, i.e. a 20° initial heading
          error. The paper's own reading with k = 1 needs up to 6 m/s.
rows      a greenhouse row path: ``rows_count`` parallel rows of ``rows_length_m``,
          ``rows_spacing_m`` apart, joined by semicircular headland turns. Each
          segment is travelled with a quintic smooth-step profile (stop at every
          row end), so v, ω and their first two derivatives are continuous.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from spray_hil.config import ScenarioConfig, ScenarioName
from spray_hil.kinematics import Pose


@dataclass(frozen=True, slots=True)
class ReferenceSample:
    """Reference pose and twist with derivatives at one instant (SI units)."""

    t_s: float
    x_m: float
    y_m: float
    theta_rad: float
    v_m_s: float
    omega_rad_s: float
    dv_m_s2: float
    domega_rad_s2: float
    ddv_m_s3: float
    ddomega_rad_s3: float

    @property
    def pose(self) -> Pose:
        return Pose(self.x_m, self.y_m, self.theta_rad)


class Trajectory(Protocol):
    name: str

    def sample(self, t_s: float) -> ReferenceSample: ...

    def path_distance(self, x_m: float, y_m: float) -> float:
        """Distance from (x, y) to the reference PATH (not the moving point)."""
        ...


def from_planar_derivatives(
    t_s: float, p: tuple[float, float], d1: tuple[float, float], d2: tuple[float, float],
    d3: tuple[float, float], d4: tuple[float, float],
) -> ReferenceSample:
    """Twist and its derivatives of a curve given by (x, y) and four time derivatives."""
    x1, y1 = d1
    x2, y2 = d2
    x3, y3 = d3
    x4, y4 = d4
    d = x1 * x1 + y1 * y1  # v²
    v = math.sqrt(d)
    dv = (x1 * x2 + y1 * y2) / v
    ddv = (x2 * x2 + y2 * y2 + x1 * x3 + y1 * y3 - dv * dv) / v
    n = x1 * y2 - y1 * x2
    n1 = x1 * y3 - y1 * x3
    n2 = x2 * y3 + x1 * y4 - y2 * x3 - y1 * x4
    d1_ = 2.0 * (x1 * x2 + y1 * y2)
    d2_ = 2.0 * (x2 * x2 + y2 * y2 + x1 * x3 + y1 * y3)
    w = n / d
    dw = n1 / d - n * d1_ / (d * d)
    ddw = n2 / d - 2.0 * n1 * d1_ / (d * d) - n * d2_ / (d * d) + 2.0 * n * d1_ * d1_ / (d * d * d)
    return ReferenceSample(t_s, p[0], p[1], math.atan2(y1, x1), v, w, dv, dw, ddv, ddw)


@dataclass(frozen=True, slots=True)
class StraightLine:
    speed_m_s: float
    y_m: float = 1.0
    x0_m: float = 0.0
    name: str = "straight"
    initial_pose: Pose = Pose(0.0, 0.0, math.pi / 3)

    def sample(self, t_s: float) -> ReferenceSample:
        return ReferenceSample(t_s, self.x0_m + self.speed_m_s * t_s, self.y_m, 0.0, self.speed_m_s, 0.0, 0.0, 0.0, 0.0, 0.0)

    def path_distance(self, x_m: float, y_m: float) -> float:
        return abs(y_m - self.y_m)


@dataclass(frozen=True, slots=True)
class Circle:
    radius_m: float
    speed_m_s: float
    name: str = "circle"
    initial_pose: Pose = Pose(0.5, 0.0, math.pi / 12)

    def sample(self, t_s: float) -> ReferenceSample:
        w = self.speed_m_s / self.radius_m
        a = w * t_s
        return ReferenceSample(
            t_s, self.radius_m * math.cos(a), self.radius_m * math.sin(a), a + math.pi / 2,
            self.speed_m_s, w, 0.0, 0.0, 0.0, 0.0,
        )

    def path_distance(self, x_m: float, y_m: float) -> float:
        return abs(math.hypot(x_m, y_m) - self.radius_m)


@dataclass(frozen=True, slots=True)
class ComparisonCurve:
    time_scale: float
    name: str = "curve"
    initial_pose: Pose = Pose(2.0, 0.0, -math.pi / 3)

    def _xy(self, u: float) -> tuple[float, float]:
        return 2.0 + u, -(2.0 * u + 2.5 * math.sin(0.5 * math.pi * u))

    def sample(self, t_s: float) -> ReferenceSample:
        k = self.time_scale
        u = k * t_s
        a = 0.5 * math.pi
        s, c = math.sin(a * u), math.cos(a * u)
        p = self._xy(u)
        d1 = (k, -k * (2.0 + 2.5 * a * c))
        d2 = (0.0, k**2 * 2.5 * a * a * s)
        d3 = (0.0, k**3 * 2.5 * a**3 * c)
        d4 = (0.0, -(k**4) * 2.5 * a**4 * s)
        return from_planar_derivatives(t_s, p, d1, d2, d3, d4)

    def path_distance(self, x_m: float, y_m: float) -> float:
        # the curve is a graph over x: minimise over a bracket around u = x − 2 (golden section)
        def dist2(u: float) -> float:
            px, py = self._xy(u)
            return (px - x_m) ** 2 + (py - y_m) ** 2

        lo, hi = x_m - 2.0 - 1.5, x_m - 2.0 + 1.5
        g = (math.sqrt(5.0) - 1.0) / 2.0
        for _ in range(40):
            m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
            if dist2(m1) < dist2(m2):
                hi = m2
            else:
                lo = m1
        return math.sqrt(dist2(0.5 * (lo + hi)))


def _smoothstep5(tau: float) -> tuple[float, float, float, float]:
    """Quintic smooth step h(τ) and its first three derivatives on [0, 1]."""
    t2 = tau * tau
    h = t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2)
    h1 = 30.0 * t2 * (1.0 - tau) ** 2
    h2 = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    h3 = 60.0 * (1.0 - 6.0 * tau + 6.0 * t2)
    return h, h1, h2, h3


@dataclass(frozen=True, slots=True)
class _Segment:
    t0_s: float
    duration_s: float
    length_m: float
    curvature_per_m: float
    start: Pose


class GreenhouseRows:
    """Boustrophedon over parallel rows joined by semicircular headland turns."""

    name = "rows"

    def __init__(self, count: int, length_m: float, spacing_m: float, peak_speed_m_s: float) -> None:
        self.initial_pose = Pose(0.0, 0.0, 0.0)
        self._segments: list[_Segment] = []
        self._rows: list[tuple[float, float]] = []  # (y, direction) per row
        radius = spacing_m / 2.0
        t, pose = 0.0, Pose(0.0, 0.0, 0.0)
        for i in range(count):
            self._rows.append((pose.y_m, 1.0 if i % 2 == 0 else -1.0))
            t, pose = self._add(t, pose, length_m, 0.0, peak_speed_m_s)
            if i + 1 < count:
                turn = 1.0 if i % 2 == 0 else -1.0  # left, then right, ...
                t, pose = self._add(t, pose, math.pi * radius, turn / radius, peak_speed_m_s)
        self._length_m = length_m
        self._radius_m = radius
        self.duration_s = t

    def _add(self, t0: float, start: Pose, length: float, kappa: float, vmax: float) -> tuple[float, Pose]:
        duration = 1.875 * length / vmax  # peak of the quintic step's speed is 1.875·L/T
        self._segments.append(_Segment(t0, duration, length, kappa, start))
        return t0 + duration, self._pose_along(start, length, kappa)

    @staticmethod
    def _pose_along(start: Pose, s: float, kappa: float) -> Pose:
        if kappa == 0.0:
            return Pose(start.x_m + s * math.cos(start.theta_rad), start.y_m + s * math.sin(start.theta_rad), start.theta_rad)
        th = start.theta_rad + kappa * s
        return Pose(
            start.x_m + (math.sin(th) - math.sin(start.theta_rad)) / kappa,
            start.y_m - (math.cos(th) - math.cos(start.theta_rad)) / kappa,
            th,
        )

    def sample(self, t_s: float) -> ReferenceSample:
        seg = self._segments[-1]
        for candidate in self._segments:
            if t_s < candidate.t0_s + candidate.duration_s:
                seg = candidate
                break
        tau = min(max((t_s - seg.t0_s) / seg.duration_s, 0.0), 1.0)
        h, h1, h2, h3 = _smoothstep5(tau)
        big_t = seg.duration_s
        s = seg.length_m * h
        v = seg.length_m * h1 / big_t
        dv = seg.length_m * h2 / big_t**2
        ddv = seg.length_m * h3 / big_t**3 if 0.0 < tau < 1.0 else 0.0
        k = seg.curvature_per_m
        p = self._pose_along(seg.start, s, k)
        return ReferenceSample(t_s, p.x_m, p.y_m, p.theta_rad, v, k * v, dv, k * dv, ddv, k * ddv)

    def path_distance(self, x_m: float, y_m: float) -> float:
        best = math.inf
        for seg in self._segments:
            if seg.curvature_per_m == 0.0:
                c, s = math.cos(seg.start.theta_rad), math.sin(seg.start.theta_rad)
                along = min(max((x_m - seg.start.x_m) * c + (y_m - seg.start.y_m) * s, 0.0), seg.length_m)
                px, py = seg.start.x_m + along * c, seg.start.y_m + along * s
                best = min(best, math.hypot(x_m - px, y_m - py))
            else:
                r = 1.0 / abs(seg.curvature_per_m)
                centre_dir = seg.start.theta_rad + math.copysign(math.pi / 2, seg.curvature_per_m)
                cx, cy = seg.start.x_m + r * math.cos(centre_dir), seg.start.y_m + r * math.sin(centre_dir)
                # the semicircle is the half of its circle ahead of the row's end
                ax, ay = x_m - cx, y_m - cy
                if math.cos(seg.start.theta_rad) * ax + math.sin(seg.start.theta_rad) * ay >= 0.0:
                    best = min(best, abs(math.hypot(ax, ay) - r))
        return best


def make_trajectory(name: ScenarioName, cfg: ScenarioConfig) -> "StraightLine | Circle | ComparisonCurve | GreenhouseRows":
    if name == "straight":
        return StraightLine(cfg.straight_speed_m_s)
    if name == "circle":
        return Circle(cfg.circle_radius_m, cfg.circle_speed_m_s)
    if name == "curve":
        return ComparisonCurve(cfg.curve_time_scale)
    if name == "rows":
        return GreenhouseRows(cfg.rows_count, cfg.rows_length_m, cfg.rows_spacing_m, cfg.rows_speed_m_s)
    raise ValueError(f"unknown scenario {name!r}")
