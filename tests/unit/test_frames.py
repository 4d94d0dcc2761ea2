"""Frames and conventions against independent computations."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from errxfer.services.core.frames import (
    AzimuthConvention,
    Frame,
    Site,
    ecef_to_geodetic,
    from_bearing,
    geodetic_to_ecef,
    local_to_geodetic,
    sigma_to_rad,
    to_bearing,
)
from errxfer.services.core.geometry import cartesian_to_polar, polar_to_cartesian, wrap_angle
from errxfer.services.core.reference import polar_rate
from tests.geodesy import ecef, enu


def test_ecef_to_geodetic_inverts_the_wgs84_definition_in_closed_form():
    # points from 1 km below the ellipsoid to 1300 km above it, at every latitude, the poles too,
    # taken back to the latitude, longitude and height `ecef` wrote them from
    rng = np.random.default_rng(7)
    lat = np.concatenate([[90.0, -90.0, 0.0, 89.999], rng.uniform(-90, 90, 2000)])
    lon = rng.uniform(-180, 180, lat.size)
    h = rng.uniform(-1000.0, 1.3e6, lat.size)
    p = np.stack([ecef(*q) for q in zip(lat, lon, h, strict=True)])
    got_lat, got_lon, got_h = ecef_to_geodetic(p)
    assert np.max(np.abs(got_lat - lat)) < 1e-11  # degrees: 1 µm
    off = np.abs(wrap_angle(np.radians(got_lon - lon)))[2:]  # (a pole's longitude is any)
    assert np.max(off * np.cos(np.radians(lat[2:]))) < 1e-13
    assert np.max(np.abs(got_h - h)) < 1e-6


SITES = [(51.47, -0.45, 25.0), (-33.95, 151.18, 6.0), (64.13, -21.94, 50.0), (0.0, 179.9, 0.0)]


@pytest.mark.parametrize("site", SITES)
def test_geodetic_fixes_reach_the_site_frame_as_an_independent_computation_says(site):
    rng = np.random.default_rng(7)
    lat0, lon0, _ = site
    for _ in range(20):
        lat = lat0 + rng.uniform(-0.5, 0.5)
        lon = lon0 + rng.uniform(-0.5, 0.5)
        h = rng.uniform(0.0, 12_000.0)
        p = geodetic_to_ecef(lat, lon, h)
        np.testing.assert_allclose(p, ecef(lat, lon, h), rtol=0, atol=1e-6)
        got = Site(geodetic=site).local(p, Frame.ECEF)
        np.testing.assert_allclose(got, enu(ecef(lat, lon, h), site), rtol=0, atol=1e-6)
        back = geodetic_to_ecef(*local_to_geodetic(got, site))
        np.testing.assert_allclose(back, p, rtol=0, atol=1e-6)


def test_ecef_velocity_turns_with_the_site_axes():
    site = SITES[0]
    p, q = geodetic_to_ecef(51.5, -0.4, 1000.0), geodetic_to_ecef(51.5001, -0.4, 1000.0)
    v_enu = Site(geodetic=site).local_velocity(q - p, Frame.ECEF)
    np.testing.assert_allclose(v_enu, enu(q, site) - enu(p, site), rtol=0, atol=1e-6)


def test_a_local_fix_needs_a_local_site_and_a_geodetic_one_a_geodetic_site():
    with pytest.raises(ValueError, match="geodetic"):
        Site(local_m=(0.0, 0.0)).local(np.zeros(3), Frame.ECEF)
    with pytest.raises(ValueError, match="local"):
        Site(local_m=None, geodetic=SITES[0]).local(np.zeros(3), Frame.LOCAL)
    np.testing.assert_allclose(
        Site(local_m=(10.0, 20.0)).local(np.array([11.0, 22.0, 5.0]), Frame.LOCAL), [1, 2, 5]
    )


@given(
    st.floats(-1e4, 1e4, allow_nan=False),
    st.sampled_from(list(AzimuthConvention)),
)
def test_azimuth_conventions_round_trip(azimuth, convention):
    full = 360.0 if convention.degrees else 2 * np.pi
    bearing = to_bearing(azimuth, convention)
    assert -np.pi < bearing <= np.pi
    back = from_bearing(bearing, convention)
    assert 0 <= back < full or np.isclose(back, full)
    assert np.isclose(np.mod(back - azimuth + full / 2, full) - full / 2, 0.0, atol=1e-7)


def test_azimuth_from_north_points_where_a_compass_says():
    north_cw_deg = AzimuthConvention.NORTH_CW_DEG
    for azimuth, east_north in [(0.0, (0, 1)), (90.0, (1, 0)), (180.0, (0, -1)), (270.0, (-1, 0))]:
        xy = polar_to_cartesian(1.0, to_bearing(azimuth, north_cw_deg))
        np.testing.assert_allclose(xy, east_north, atol=1e-12)
    assert sigma_to_rad(1.0, north_cw_deg) == pytest.approx(np.pi / 180)


def test_3d_polar_round_trips_and_its_rates_are_derivatives():
    p, v = np.array([-20_000.0, 15_000.0, 8_000.0]), np.array([180.0, -40.0, 12.0])
    z = cartesian_to_polar(p)
    np.testing.assert_allclose(polar_to_cartesian(*z), p, atol=1e-8)
    assert z[2] == pytest.approx(np.arcsin(8_000.0 / np.linalg.norm(p)))
    h = 1e-3
    numeric = cartesian_to_polar(p + v * h) - cartesian_to_polar(p - v * h)
    numeric[1] = wrap_angle(numeric[1])
    np.testing.assert_allclose(polar_rate(p, v), numeric / (2 * h), rtol=1e-6)
