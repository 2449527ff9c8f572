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

import functools
import math
from dataclasses import dataclass
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from spray_hil.config import ScenarioConfig, ScenarioName
from spray_hil.kinematics import Pose


# (t, x, y, θ, v, ω, v̇, ω̇, v̈, ω̈): the fields of ReferenceSample as a plain tuple
Sample = tuple[float, float, float, float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True, init=False)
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

    def __init__(
        self, t_s: float, x_m: float, y_m: float, theta_rad: float, v_m_s: float, omega_rad_s: float, dv_m_s2: float,
        domega_rad_s2: float, ddv_m_s3: float, ddomega_rad_s3: float,
    ) -> None:
        # two are built every control cycle (the controller's at t+T, the loop's at t): set the
        # slots directly, the generated frozen __init__ goes through object.__setattr__ per field
        # at twice the cost
        s0, s1, s2, s3, s4, s5, s6, s7, s8, s9 = _set_ref
        s0(self, t_s)
        s1(self, x_m)
        s2(self, y_m)
        s3(self, theta_rad)
        s4(self, v_m_s)
        s5(self, omega_rad_s)
        s6(self, dv_m_s2)
        s7(self, domega_rad_s2)
        s8(self, ddv_m_s3)
        s9(self, ddomega_rad_s3)

    @property
    def pose(self) -> Pose:
        return Pose(self.x_m, self.y_m, self.theta_rad)


_set_ref = tuple(ReferenceSample.__dict__[name].__set__ for name in ReferenceSample.__slots__)


class Trajectory(Protocol):
    name: str

    def sample(self, t_s: float) -> ReferenceSample: ...

    def sample_fields(self, t_s: float) -> Sample:
        """:meth:`sample`'s fields as a plain tuple (the real-time loop's state row reads three of them)."""
        ...

    def path_distance(self, x_m: float, y_m: float) -> float:
        """Distance from (x, y) to the reference PATH (not the moving point)."""
        ...


def from_planar_derivatives(
    t_s: float, p: tuple[float, float], d1: tuple[float, float], d2: tuple[float, float],
    d3: tuple[float, float], d4: tuple[float, float],
) -> ReferenceSample:
    """Twist and its derivatives of a curve given by (x, y) and four time derivatives."""
    return ReferenceSample(*planar_sample(t_s, p[0], p[1], d1[0], d1[1], d2[0], d2[1], d3[0], d3[1], d4[0], d4[1]))


def planar_sample(
    t_s: float, px: float, py: float, x1: float, y1: float, x2: float, y2: float, x3: float, y3: float, x4: float, y4: float
) -> Sample:
    """:func:`from_planar_derivatives` on plain floats, as a :data:`Sample` tuple."""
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
    return (t_s, px, py, math.atan2(y1, x1), v, w, dv, dw, ddv, ddw)


# Per-scenario sample functions on plain floats: the classes below and the compiled offline loop
# (spray_hil/offline_kernel.py) call the same code. Powers are math.pow, which is what float ** int
# evaluates in CPython; numba would expand ** into repeated products with other rounding.


def square(x: float) -> float:
    """x ** 2 as CPython evaluates it, libm pow(x, 2.0), also when compiled.

    LLVM rewrites pow(x, 2.0) with a constant exponent into x·x, which differs from
    libm's pow by one ulp now and then; the exponent 2 + 0·x (x finite) is the same
    number but not a constant it may fold.
    """
    return math.pow(x, 2.0 + 0.0 * x)


def straight_sample(t_s: float, x0_m: float, y_m: float, speed_m_s: float) -> Sample:
    return (t_s, x0_m + speed_m_s * t_s, y_m, 0.0, speed_m_s, 0.0, 0.0, 0.0, 0.0, 0.0)


def circle_sample(t_s: float, radius_m: float, speed_m_s: float) -> Sample:
    w = speed_m_s / radius_m
    a = w * t_s
    return (t_s, radius_m * math.cos(a), radius_m * math.sin(a), a + math.pi / 2, speed_m_s, w, 0.0, 0.0, 0.0, 0.0)


def curve_sample(t_s: float, time_scale: float) -> Sample:
    k = time_scale
    u = k * t_s
    a = 0.5 * math.pi
    s, c = math.sin(a * u), math.cos(a * u)
    px, py = 2.0 + u, -(2.0 * u + 2.5 * math.sin(0.5 * math.pi * u))
    return planar_sample(
        t_s, px, py, k, -k * (2.0 + 2.5 * a * c), 0.0, square(k) * 2.5 * a * a * s,
        0.0, math.pow(k, 3.0) * 2.5 * math.pow(a, 3.0) * c, 0.0, -math.pow(k, 4.0) * 2.5 * math.pow(a, 4.0) * s,
    )


SEGMENT_FIELDS = 7  # (t0, duration, length, curvature, start x, start y, start θ) per rows segment


def pose_along(x_m: float, y_m: float, theta_rad: float, s_m: float, kappa_per_m: float) -> tuple[float, float, float]:
    """The pose after ``s_m`` along an arc of curvature ``kappa_per_m`` from (x, y, θ)."""
    if kappa_per_m == 0.0:
        return x_m + s_m * math.cos(theta_rad), y_m + s_m * math.sin(theta_rad), theta_rad
    th = theta_rad + kappa_per_m * s_m
    return (
        x_m + (math.sin(th) - math.sin(theta_rad)) / kappa_per_m,
        y_m - (math.cos(th) - math.cos(theta_rad)) / kappa_per_m,
        th,
    )


def rows_sample(t_s: float, segments: Sequence[float]) -> Sample:
    """The rows reference at t from its flat segment table (SEGMENT_FIELDS per segment)."""
    n = len(segments) // SEGMENT_FIELDS
    base = (n - 1) * SEGMENT_FIELDS
    for i in range(n):
        if t_s < segments[i * SEGMENT_FIELDS] + segments[i * SEGMENT_FIELDS + 1]:
            base = i * SEGMENT_FIELDS
            break
    t0, big_t, length, k = segments[base], segments[base + 1], segments[base + 2], segments[base + 3]
    tau = min(max((t_s - t0) / big_t, 0.0), 1.0)
    h, h1, h2, h3 = _smoothstep5(tau)
    s = length * h
    v = length * h1 / big_t
    dv = length * h2 / square(big_t)
    ddv = length * h3 / math.pow(big_t, 3.0) if 0.0 < tau < 1.0 else 0.0
    x, y, th = pose_along(segments[base + 4], segments[base + 5], segments[base + 6], s, k)
    return (t_s, x, y, th, v, k * v, dv, k * dv, ddv, k * ddv)


@dataclass(frozen=True, slots=True)
class StraightLine:
    speed_m_s: float
    y_m: float = 1.0
    x0_m: float = 0.0
    name: str = "straight"
    initial_pose: Pose = Pose(0.0, 0.0, math.pi / 3)

    def sample(self, t_s: float) -> ReferenceSample:
        return ReferenceSample(*self.sample_fields(t_s))

    def sample_fields(self, t_s: float) -> Sample:
        return straight_sample(t_s, self.x0_m, self.y_m, self.speed_m_s)

    def path_distance(self, x_m: float, y_m: float) -> float:
        return abs(y_m - self.y_m)

    def path_distances(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`path_distance` of many points at once (the same float operations)."""
        return np.abs(y_m - self.y_m)


@dataclass(frozen=True, slots=True)
class Circle:
    radius_m: float
    speed_m_s: float
    name: str = "circle"
    initial_pose: Pose = Pose(0.5, 0.0, math.pi / 12)

    def sample(self, t_s: float) -> ReferenceSample:
        return ReferenceSample(*self.sample_fields(t_s))

    def sample_fields(self, t_s: float) -> Sample:
        return circle_sample(t_s, self.radius_m, self.speed_m_s)

    def path_distance(self, x_m: float, y_m: float) -> float:
        # the square root of a sum of products, not math.hypot: numpy computes it to the same bits
        return abs(math.sqrt(x_m * x_m + y_m * y_m) - self.radius_m)

    def path_distances(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`path_distance` of many points at once (the same float operations)."""
        return np.abs(np.sqrt(x_m * x_m + y_m * y_m) - self.radius_m)


@dataclass(frozen=True, slots=True)
class ComparisonCurve:
    time_scale: float
    name: str = "curve"
    initial_pose: Pose = Pose(2.0, 0.0, -math.pi / 3)

    def _xy(self, u: float) -> tuple[float, float]:
        return 2.0 + u, -(2.0 * u + 2.5 * math.sin(0.5 * math.pi * u))

    def sample(self, t_s: float) -> ReferenceSample:
        return ReferenceSample(*self.sample_fields(t_s))

    def sample_fields(self, t_s: float) -> Sample:
        return curve_sample(t_s, self.time_scale)

    def path_distance(self, x_m: float, y_m: float) -> float:
        return curve_path_distance(x_m, y_m)

    def path_distances(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`path_distance` of many points at once (compiled where numba is installed: same operations)."""
        return _many(_path_kernels()[0], x_m, y_m, curve_path_distance)


def _curve_dist2(u: float, x_m: float, y_m: float) -> float:
    dx, dy = 2.0 + u - x_m, -(2.0 * u + 2.5 * math.sin(0.5 * math.pi * u)) - y_m
    return dx * dx + dy * dy  # products, not ** 2: Python's pow and compiled code agree on them to the bit


def curve_path_distance(x_m: float, y_m: float) -> float:
    """Distance from (x, y) to the comparison curve's path (plain floats, numba-compilable)."""
    # the curve is a graph over x: minimise over a bracket around u = x − 2 (golden section)
    lo, hi = x_m - 2.0 - 1.5, x_m - 2.0 + 1.5
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(40):
        m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
        if _curve_dist2(m1, x_m, y_m) < _curve_dist2(m2, x_m, y_m):
            hi = m2
        else:
            lo = m1
    return math.sqrt(_curve_dist2(0.5 * (lo + hi), x_m, y_m))


def _smoothstep5(tau: float) -> tuple[float, float, float, float]:
    """Quintic smooth step h(τ) and its first three derivatives on [0, 1]."""
    t2 = tau * tau
    h = t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2)
    h1 = 30.0 * t2 * square(1.0 - tau)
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
        self._table = self.segments
        self._table_array = np.array(self._table, dtype=np.float64)  # for the compiled path distances

    def _add(self, t0: float, start: Pose, length: float, kappa: float, vmax: float) -> tuple[float, Pose]:
        duration = 1.875 * length / vmax  # peak of the quintic step's speed is 1.875·L/T
        self._segments.append(_Segment(t0, duration, length, kappa, start))
        return t0 + duration, self._pose_along(start, length, kappa)

    @staticmethod
    def _pose_along(start: Pose, s: float, kappa: float) -> Pose:
        return Pose(*pose_along(start.x_m, start.y_m, start.theta_rad, s, kappa))

    @property
    def segments(self) -> tuple[float, ...]:
        """The flat segment table :func:`rows_sample` reads (SEGMENT_FIELDS per segment)."""
        return tuple(
            v for g in self._segments
            for v in (g.t0_s, g.duration_s, g.length_m, g.curvature_per_m, g.start.x_m, g.start.y_m, g.start.theta_rad)
        )

    def sample(self, t_s: float) -> ReferenceSample:
        return ReferenceSample(*self.sample_fields(t_s))

    def sample_fields(self, t_s: float) -> Sample:
        return rows_sample(t_s, self._table)

    def path_distance(self, x_m: float, y_m: float) -> float:
        return rows_path_distance(x_m, y_m, self._table)

    def path_distances(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`path_distance` of many points at once (compiled where numba is installed: same operations)."""
        return _many(_path_kernels()[1], x_m, y_m, lambda x, y: rows_path_distance(x, y, self._table),
                     self._table_array)


def rows_path_distance(x_m: float, y_m: float, segments: Sequence[float]) -> float:
    """Distance from (x, y) to the rows' path, from the flat segment table (plain floats, numba-compilable).

    Square roots of sums of products, not math.hypot: compiled code computes those to the same bits.
    """
    best = math.inf
    for base in range(0, len(segments), SEGMENT_FIELDS):
        length, kappa = segments[base + 2], segments[base + 3]
        sx, sy, sth = segments[base + 4], segments[base + 5], segments[base + 6]
        if kappa == 0.0:
            c, s = math.cos(sth), math.sin(sth)
            along = min(max((x_m - sx) * c + (y_m - sy) * s, 0.0), length)
            dx, dy = x_m - (sx + along * c), y_m - (sy + along * s)
            best = min(best, math.sqrt(dx * dx + dy * dy))
        else:
            r = 1.0 / abs(kappa)
            centre_dir = sth + math.copysign(math.pi / 2, kappa)
            cx, cy = sx + r * math.cos(centre_dir), sy + r * math.sin(centre_dir)
            # the semicircle is the half of its circle ahead of the row's end
            ax, ay = x_m - cx, y_m - cy
            if math.cos(sth) * ax + math.sin(sth) * ay >= 0.0:
                best = min(best, abs(math.sqrt(ax * ax + ay * ay) - r))
    return best


def _curve_many(x_m: NDArray[np.float64], y_m: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    for k in range(x_m.shape[0]):
        out[k] = curve_path_distance(x_m[k], y_m[k])


def _rows_many(x_m: NDArray[np.float64], y_m: NDArray[np.float64], out: NDArray[np.float64],
               segments: NDArray[np.float64]) -> None:
    for k in range(x_m.shape[0]):
        out[k] = rows_path_distance(x_m[k], y_m[k], segments)


def _many(kernel: Callable[..., None] | None, x_m: NDArray[np.float64], y_m: NDArray[np.float64],
          one: Callable[[float, float], float], *extra: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.empty(x_m.shape[0], dtype=np.float64)
    if kernel is None:
        for k in range(out.shape[0]):
            out[k] = one(float(x_m[k]), float(y_m[k]))
    else:
        kernel(x_m, y_m, out, *extra)
    return out


@functools.cache
def _path_kernels() -> tuple[Callable[..., None] | None, Callable[..., None] | None]:
    """numba builds of the curve's and the rows' many-point path distances (the same operations), or Nones.

    The real-time loop's books call them 16 cycles at a time: in Python the curve's golden section
    costs ≈ 20 µs a cycle at 1 kHz.
    """
    try:
        import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]
        from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]
    except ImportError:
        return None, None
    for helper in (_curve_dist2, curve_path_distance, rows_path_distance):
        register_jitable(helper)
    vec, out = numba.float64[:], numba.float64[::1]
    options = {"cache": True, "fastmath": False, "error_model": "python"}
    curve = numba.njit(numba.void(vec, vec, out), **options)(_curve_many)
    rows = numba.njit(numba.void(vec, vec, out, numba.float64[::1]), **options)(_rows_many)
    return curve, rows


def end_time_s(trajectory: object) -> float | None:
    """When the reference ends, for a run until stopped; None if it goes on for ever.

    ``straight`` continues along its line, ``circle`` goes round again, ``curve``
    continues along its graph: a run of these lasts until stopped. ``rows`` ends
    at the end of its last row (``rows_count`` rows, the reference at rest there);
    a longer shift is configured with more or longer rows, not by repeating the
    pattern, whose start is elsewhere than its end for an odd ``rows_count``.
    """
    return getattr(trajectory, "duration_s", None) if isinstance(trajectory, GreenhouseRows) else None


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
