import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from errxfer.services.core.geometry import (
    cartesian_error,
    cartesian_to_polar,
    polar_to_cartesian,
    polar_to_cartesian_covariance,
    wrap_angle,
)

PI = np.pi


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [
        (0.0, 0.0),
        (PI, PI),
        (-PI, PI),
        (3 * PI, PI),
        (-3 * PI, PI),
        (2 * PI, 0.0),
        (PI + 0.1, -PI + 0.1),
        (-PI - 0.1, PI - 0.1),
        (7.0, 7.0 - 2 * PI),
    ],
)
def test_wrap_angle_closed_form(angle, wrapped):
    assert wrap_angle(angle) == pytest.approx(wrapped, abs=1e-12)


@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_wrap_angle_lands_in_half_open_interval_and_keeps_the_angle(a):
    w = float(wrap_angle(a))
    assert -PI < w <= PI
    turns = (a - w) / (2 * PI)
    assert turns == pytest.approx(round(turns), abs=1e-9)


def test_difference_across_pi_wraps_to_the_short_way():
    assert wrap_angle((-PI + 0.001) - (PI - 0.001)) == pytest.approx(0.002, abs=1e-12)


@pytest.mark.parametrize(
    ("x", "y", "bearing"),
    [
        (1, 1, PI / 4),
        (-1, 1, 3 * PI / 4),
        (-1, -1, -3 * PI / 4),
        (1, -1, -PI / 4),
        (-1, 0, PI),
        (0, 2, PI / 2),
    ],
)
def test_bearing_by_atan2_in_all_quadrants(x, y, bearing):
    r, theta = cartesian_to_polar([x, y])
    assert r == pytest.approx(np.hypot(x, y))
    assert theta == pytest.approx(bearing)
    # The paper's arcsin(y/r) agrees only for x >= 0.
    assert (np.arcsin(y / r) == pytest.approx(bearing)) == (x >= 0)


def test_polar_cartesian_round_trip():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-5e4, 5e4, size=(1000, 2))
    back = polar_to_cartesian(*cartesian_to_polar(xy).T)
    np.testing.assert_allclose(back, xy, rtol=0, atol=1e-8)


def test_eq2_equals_the_papers_expanded_form_and_the_direct_difference():
    rng = np.random.default_rng(4)
    r = rng.uniform(1e3, 5e4, 500)
    th = rng.uniform(-PI, PI, 500)
    dr = rng.normal(0, 100, 500)
    dth = rng.normal(0, 0.01, 500)
    got = cartesian_error(r, th, dr, dth)
    c, s, ct, st_ = np.cos(th), np.sin(th), np.cos(dth), np.sin(dth)
    x_paper = r * c * (ct - 1) - dr * s * st_ - r * s * st_ + dr * c * ct
    y_paper = r * s * (ct - 1) + dr * c * st_ + r * c * st_ + dr * s * ct
    np.testing.assert_allclose(got, np.stack([x_paper, y_paper], -1), atol=1e-7)
    direct = np.stack([(r + dr) * np.cos(th + dth), (r + dr) * np.sin(th + dth)], -1) - np.stack(
        [r * c, r * s], -1
    )
    np.testing.assert_allclose(got, direct, atol=1e-7)


def test_covariance_on_the_x_axis_is_range_and_cross_range():
    p = polar_to_cartesian_covariance(1e4, 0.0, np.diag([100.0**2, 0.001**2]))
    np.testing.assert_allclose(p, np.diag([1e4, (1e4 * 0.001) ** 2]), atol=1e-9)


def test_covariance_matches_monte_carlo_of_the_exact_conversion():
    rng = np.random.default_rng(5)
    r, th, sr, st_ = 36_000.0, 0.98, 100.0, 0.001
    n = 400_000
    xy = polar_to_cartesian(r + rng.normal(0, sr, n), th + rng.normal(0, st_, n))
    empirical = np.cov(xy.T)
    predicted = polar_to_cartesian_covariance(r, th, np.diag([sr**2, st_**2]))
    np.testing.assert_allclose(empirical, predicted, rtol=0.02, atol=20.0)


def test_a_3d_plot_projects_to_the_ground_with_its_covariance():
    from errxfer.services.core.geometry import ground_position

    r, b, e = 40_000.0, 0.7, 0.2
    cov = np.diag([50.0**2, 0.001**2, 0.002**2])
    xy, cov_xy = ground_position(r, b, e, cov)
    np.testing.assert_allclose(xy, r * np.cos(e) * np.array([np.cos(b), np.sin(b)]))
    rng = np.random.default_rng(2)
    draws = rng.multivariate_normal([r, b, e], cov, 200_000)
    ground = polar_to_cartesian(draws[:, 0], draws[:, 1], draws[:, 2])[:, :2]
    np.testing.assert_allclose(np.cov(ground.T), cov_xy, rtol=0.02, atol=1.0)
    flat_xy, flat_cov = ground_position(r, b, None, cov[:2, :2])
    np.testing.assert_allclose(flat_xy, polar_to_cartesian(r, b))
    assert flat_cov.shape == (2, 2)
