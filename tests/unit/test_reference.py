import numpy as np
import pytest

from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.core.reference import Reference, reference_error


def make(gps_xy, z, sigma=(100.0, 0.001), gps_sigma=1.0):
    return Reference(
        z=np.asarray(z, float),
        sigma=np.asarray(sigma),
        gps_m=np.asarray(gps_xy, float),
        gps_sigma_m=np.asarray(gps_sigma),
    )


@pytest.mark.parametrize("gps", [(20_000, 30_000), (-20_000, 30_000), (-20_000, -30_000)])
def test_eq4_recovers_a_known_error_in_every_quadrant(gps):
    r, th = cartesian_to_polar(gps)
    delta, _ = reference_error(make(gps, [r + 42.0, th - 0.003]))
    np.testing.assert_allclose(delta, [42.0, -0.003], atol=1e-9)


def test_eq4_bearing_error_wraps_across_pi():
    gps = (-10_000.0, 1e-3 * 10_000.0)  # bearing just under π
    _, th = cartesian_to_polar(gps)
    plot_bearing = th + 0.002 - 2 * np.pi  # just over -π, as the radar reports it
    delta, _ = reference_error(make(gps, [10_000.0, plot_bearing]))
    assert delta[1] == pytest.approx(0.002, abs=1e-9)


def test_variance_adds_the_gps_error_seen_in_each_channel():
    gps = (30_000.0, 40_000.0)  # r = 50 km
    _, var = reference_error(make(gps, [50_000.0, 0.9], sigma=(100.0, 0.001), gps_sigma=2.0))
    np.testing.assert_allclose(var, [100.0**2 + 4.0, 0.001**2 + 4.0 / 50_000.0**2])


def test_gps_at_the_site_is_refused():
    with pytest.raises(ValueError, match="radar site"):
        reference_error(make((0.0, 0.0), [1.0, 0.0]))
