"""Reference trajectories: analytic derivatives agree with finite differences; poses follow eq. 1."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.config import ScenarioConfig
from spray_hil.trajectories import ReferenceSample, make_trajectory

H = 1e-5


def _fd(traj, t: float) -> tuple[ReferenceSample, ReferenceSample, ReferenceSample]:
    return traj.sample(t - H), traj.sample(t), traj.sample(t + H)


@pytest.mark.parametrize("name", ["straight", "circle", "curve", "rows"])
def test_derivatives_match_finite_differences(name: str) -> None:
    traj = make_trajectory(name, ScenarioConfig())
    for t in (0.3, 1.7, 4.2, 7.9, 12.5):
        a, b, c = _fd(traj, t)
        assert (c.v_m_s - a.v_m_s) / (2 * H) == pytest.approx(b.dv_m_s2, abs=1e-4)
        assert (c.omega_rad_s - a.omega_rad_s) / (2 * H) == pytest.approx(b.domega_rad_s2, abs=1e-4)
        assert (c.dv_m_s2 - a.dv_m_s2) / (2 * H) == pytest.approx(b.ddv_m_s3, abs=1e-3)
        assert (c.domega_rad_s2 - a.domega_rad_s2) / (2 * H) == pytest.approx(b.ddomega_rad_s3, abs=1e-3)
        # eq. 1: the pose moves along its heading at speed v and turns at ω
        assert (c.x_m - a.x_m) / (2 * H) == pytest.approx(b.v_m_s * math.cos(b.theta_rad), abs=1e-5)
        assert (c.y_m - a.y_m) / (2 * H) == pytest.approx(b.v_m_s * math.sin(b.theta_rad), abs=1e-5)
        dth = math.remainder(c.theta_rad - a.theta_rad, 2 * math.pi)
        assert dth / (2 * H) == pytest.approx(b.omega_rad_s, abs=1e-4)


def test_paper_scenarios_geometry() -> None:
    cfg = ScenarioConfig()
    line = make_trajectory("straight", cfg)
    assert line.initial_pose.theta_rad == pytest.approx(math.pi / 3)
    assert line.path_distance(0.0, 0.0) == 1.0
    circle = make_trajectory("circle", cfg)
    s = circle.sample(2.0)
    assert math.hypot(s.x_m, s.y_m) == pytest.approx(1.0) and circle.path_distance(0.5, 0.0) == pytest.approx(0.5)
    curve = make_trajectory("curve", cfg)
    s0 = curve.sample(0.0)
    assert (s0.x_m, s0.y_m) == (2.0, 0.0)
    assert math.degrees(s0.theta_rad) == pytest.approx(-80.4, abs=0.1)  # 20° off the robot's −60°


def test_rows_stop_at_row_ends_and_cover_the_rows() -> None:
    cfg = ScenarioConfig(rows_count=3, rows_length_m=4.0, rows_spacing_m=0.8)
    rows = make_trajectory("rows", cfg)
    end_first_row = 1.875 * 4.0 / cfg.rows_speed_m_s
    s = rows.sample(end_first_row)
    assert (s.x_m, s.y_m) == (pytest.approx(4.0), pytest.approx(0.0, abs=1e-12))
    assert s.v_m_s == pytest.approx(0.0, abs=1e-9) and s.omega_rad_s == pytest.approx(0.0, abs=1e-9)
    end = rows.sample(rows.duration_s + 1.0)
    assert end.y_m == pytest.approx(1.6) and end.x_m == pytest.approx(4.0)
    assert rows.path_distance(2.0, 0.8) == pytest.approx(0.0, abs=1e-12)
    assert rows.path_distance(4.4, 0.4) == pytest.approx(0.0, abs=1e-9)  # on the headland turn


@settings(max_examples=50, deadline=None)
@given(st.sampled_from(["straight", "circle", "curve", "rows"]),
       st.lists(st.tuples(st.floats(-3.0, 6.0), st.floats(-4.0, 4.0)), min_size=1, max_size=40))
def test_the_many_point_path_distance_is_the_one_point_one_bit_for_bit(scenario: str,
                                                                      points: list[tuple[float, float]]) -> None:
    """What the loop's books and the compiled simulator use many points at a time (compiled where numba is
    installed) is path_distance of each point, to the bit: the offline traces depend on it."""
    traj = make_trajectory(scenario, ScenarioConfig())
    x = np.array([p[0] for p in points])
    y = np.array([p[1] for p in points])
    many = traj.path_distances(x, y)
    assert many.shape == x.shape and many.dtype == np.float64
    assert many.tolist() == [traj.path_distance(px, py) for px, py in points]
