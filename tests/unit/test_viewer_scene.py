"""The viewer's drawing geometry and bias channels, without Rerun: closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from errxfer.schemas.messages import BiasParameter, BiasState
from errxfer.services.viewer.scene import ellipses, estimates, extent_of, fit, scale_bar


@pytest.mark.parametrize(
    ("width_m", "length_m", "label"),
    [
        (36_000.0, 5000.0, "5 km"),
        (10_000.0, 2000.0, "2 km"),
        (4_999.0, 500.0, "500 m"),
        (5_000.0, 1000.0, "1 km"),
        (600.0, 100.0, "100 m"),
    ],
)
def test_the_scale_bar_is_the_largest_1_2_5_length_within_a_fifth_of_the_width(
    width_m, length_m, label
):
    bar, text = scale_bar((-100.0, 50.0, -100.0 + width_m, 1050.0))
    assert text == label
    assert bar[1, 0] - bar[0, 0] == pytest.approx(length_m)
    assert bar[0, 1] == bar[1, 1] == pytest.approx(50.0 + 0.05 * 1000.0)  # its lower left
    assert bar[0, 0] == pytest.approx(-100.0 + 0.05 * width_m)


def test_a_scale_bar_needs_a_width():
    with pytest.raises(ValueError, match="empty extent"):
        scale_bar((1.0, 0.0, 1.0, 5.0))


def test_fit_pads_by_a_tenth_of_the_larger_span_and_at_least_the_least():
    assert fit((0.0, 0.0, 20_000.0, 30_000.0)) == (-3000.0, -3000.0, 23_000.0, 33_000.0)
    assert fit((0.0, 0.0, 100.0, 50.0)) == (-1000.0, -1000.0, 1100.0, 1050.0)
    assert extent_of([[1.0, 5.0], [-2.0, 7.0], [0.0, 6.0]]) == (-2.0, 5.0, 1.0, 7.0)


def test_ellipses_are_the_1_sigma_contours_of_their_covariances():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((6, 2, 2)) * [[30.0], [10.0]]
    cov = a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(2)
    centre = rng.uniform(-5e4, 5e4, (6, 2))
    strips = ellipses(centre, cov, points=33)
    assert strips.shape == (6, 33, 2)
    d = strips - centre[:, None, :]
    form = np.einsum("nki,nij,nkj->nk", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(form, 1.0, rtol=1e-9)
    np.testing.assert_allclose(strips[:, 0], strips[:, -1])  # closed
    # a diagonal covariance: the semi-axes are the sigmas along x and y
    one = ellipses([[0.0, 0.0]], [np.diag([9.0, 4.0])], points=5)[0]
    np.testing.assert_allclose(np.abs(one).max(axis=0), [3.0, 2.0])


def _state(**fields) -> BiasState:
    base = {
        "sensor_id": "R1",
        "calibrator": "bias_model",
        "range_m": 150.0,
        "bearing_rad": 0.002,
        "variance_range_m2": 4.0,
        "variance_bearing_rad2": 1e-8,
        "samples": 3,
    }
    return BiasState.model_validate(base | fields)


def test_estimates_give_each_calibrated_channel_in_si_with_its_panel_and_unit():
    got = estimates(
        _state(
            parameters={
                "range_offset_m": BiasParameter(value=150.0, variance=4.0, observable=True),
                "bearing_offset_rad": BiasParameter(value=0.002, variance=1e-8, observable=True),
                "range_gain": BiasParameter(value=0.002, variance=1e-8, observable=True),
                "time_offset_s": BiasParameter(value=0.0, variance=25.0, observable=False),
            }
        )
    )
    assert set(got) == {"range_m", "bearing_rad", "range_gain"}  # the clock: not observable
    channel, value, sigma = got["bearing_rad"]
    assert (channel.path, channel.title, value * channel.scale) == (
        "bearing_mrad",
        "bearing offset, mrad",
        pytest.approx(2.0),
    )
    assert sigma == pytest.approx(1e-4)
    channel, value, sigma = got["range_gain"]
    assert (channel.path, value * channel.scale, sigma * channel.scale) == (
        "range_gain_ppm",
        pytest.approx(2000.0),
        pytest.approx(100.0),
    )


def test_estimates_wait_for_a_calibration_and_add_the_sensor_s_own_azimuth():
    assert estimates(_state(variance_range_m2=None, variance_bearing_rad2=None)) == {}
    got = estimates(
        _state(
            azimuth_convention="north_cw_deg", azimuth_offset=-0.1146, sigma_azimuth_offset=0.006
        )
    )
    channel, value, sigma = got["azimuth_north_cw_deg"]
    assert (channel.title, value, sigma) == ("bearing offset, north_cw_deg", -0.1146, 0.006)
