"""Positions at long range (to 400 km, geodetic sites) against closed forms: WGS-84 by its
definition and the ENU rotation (`tests.geodesy`), the map of a geodetic origin (east, north of
the footprint in the origin's tangent plane, heights above the ellipsoid) written out here."""

import numpy as np
import pytest

from errxfer.schemas import GpsFix, RadarPlot, Scenario, TruthState
from errxfer.services.core.frames import (
    Frame,
    Site,
    geodetic_to_ecef,
    geodetic_to_map,
    map_to_geodetic,
)
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.simulator.feed import feed
from errxfer.services.sites import MapSites
from errxfer.services.tracker.engine import TrackerEngine
from errxfer.services.tracker.service import TrackerSettings
from tests.geodesy import ecef, enu

ORIGIN = (48.0, 11.0, 500.0)
FL350 = 10_668.0  # m above the ellipsoid (taking the geoid and the standard atmosphere as it)


def on_map(lat: float, lon: float, h: float) -> np.ndarray:
    """The map (x, y, h) of a geodetic point, by its definition."""
    return np.append(enu(ecef(lat, lon, ORIGIN[2]), ORIGIN)[:2], h - ORIGIN[2])


def off_map(x: float, y: float) -> tuple[float, float]:
    """The footprint's latitude and longitude of a map point: Newton in (lat, lon) on `on_map`
    (another route than the code's, which walks the tangent plane's vertical)."""
    q = np.array(ORIGIN[:2])
    for _ in range(8):
        f = on_map(q[0], q[1], ORIGIN[2])[:2] - [x, y]
        ahead = [on_map(q[0] + d[0], q[1] + d[1], ORIGIN[2])[:2] for d in np.eye(2) * 1e-6]
        behind = [on_map(q[0] - d[0], q[1] - d[1], ORIGIN[2])[:2] for d in np.eye(2) * 1e-6]
        jac = np.column_stack([(a - b) / 2e-6 for a, b in zip(ahead, behind, strict=True)])
        q = q - np.linalg.solve(jac, f)
    return float(q[0]), float(q[1])


def destination(
    site: tuple[float, float, float], azimuth_deg: float, d_m: float
) -> tuple[float, float]:
    """A point d along a great circle of the mean sphere from the site (where, does not matter)."""
    lat1, lon1, b, d = (
        np.radians(site[0]),
        np.radians(site[1]),
        np.radians(azimuth_deg),
        d_m / 6371e3,
    )
    lat2 = np.arcsin(np.sin(lat1) * np.cos(d) + np.cos(lat1) * np.sin(d) * np.cos(b))
    lon2 = lon1 + np.arctan2(
        np.sin(b) * np.sin(d) * np.cos(lat1), np.cos(d) - np.sin(lat1) * np.sin(lat2)
    )
    return float(np.degrees(lat2)), float(np.degrees(lon2))


def test_the_map_of_a_geodetic_origin_and_its_inverse_are_as_defined():
    rng = np.random.default_rng(3)
    for _ in range(30):
        lat, lon = destination(ORIGIN, rng.uniform(0, 360), rng.uniform(0, 450e3))
        h = rng.uniform(-100.0, 15_000.0)
        want = on_map(lat, lon, h)
        np.testing.assert_allclose(geodetic_to_map(lat, lon, h, ORIGIN), want, rtol=0, atol=1e-6)
        np.testing.assert_allclose(
            map_to_geodetic(want, ORIGIN), [*off_map(*want[:2]), h], rtol=0, atol=1e-9
        )


def long_range(sensor: dict, site: dict | None = None, **feed_: object) -> Scenario:
    """A reference from 400 km in to 360 km at FL350 and two targets at 250 and 120 km, over
    a geodetic origin; the radar's noise at the schema's minimum, its bias none."""
    h = FL350 - ORIGIN[2]
    return Scenario.model_validate(
        {
            "steps": 20,
            "dt_s": 10.0,
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [0, 400e3],
                    "velocity_mps": [0, -200],
                    "altitude_m": h,
                },
                {"id": "T2", "start_m": [-250e3, 10e3], "velocity_mps": [220, 0], "altitude_m": h},
                {
                    "id": "T3",
                    "start_m": [80e3, -90e3],
                    "velocity_mps": [0, 150],
                    "altitude_m": 3000.0,
                    "climb_mps": 10.0,
                },
            ],
            "sensors": [
                {
                    "id": "R1",
                    "site": site or {"z_m": 40.0},
                    "noise": {
                        "sigma_range_m": 1e-3,
                        "sigma_bearing_rad": 1e-6,
                        "sigma_elevation_rad": 1e-6,
                    },
                    **sensor,
                }
            ],
            "gps": {"sigma_m": 1e-3},
            "feed": {"gps_origin": ORIGIN, "truth": True, **feed_},
        }
    )


@pytest.mark.parametrize("elevation", [True, False], ids=["3d", "2d-slant"])
def test_the_simulator_flies_its_targets_at_their_height_above_the_ellipsoid_at_every_range(
    elevation,
):
    """A fix of the reference at FL350 says 10.7 km above the ellipsoid whether at 400 km or at
    360 km, over its map position; every plot is the true point's (r, θ[, φ]) in the radar's
    ENU (the tangent plane's heights put it 12.5 km higher at 400 km: 400 m of range, 31 mrad of
    elevation)."""
    scenario = long_range({"elevation": elevation}, mode_c=not elevation)
    messages = feed(scenario, seed=1)
    truth: dict[tuple[str | None, float], TruthState] = {
        (m.target_id, m.t_s): m for m in messages if isinstance(m, TruthState)
    }
    site = (*ORIGIN[:2], ORIGIN[2] + 40.0)
    fixes = [m for m in messages if isinstance(m, GpsFix)]
    assert len(fixes) > 150
    for fix in fixes:  # the reference flies straight down the map's y axis at 200 m/s
        assert fix.lat_deg is not None and fix.lon_deg is not None and fix.alt_m is not None
        assert fix.alt_m == pytest.approx(FL350, abs=0.01)
        want = [0.0, 400e3 - 200.0 * fix.t_s]
        np.testing.assert_allclose(on_map(fix.lat_deg, fix.lon_deg, fix.alt_m)[:2], want, atol=0.01)
    heights: dict[str | None, tuple[float, float]] = {
        tg.id: (tg.altitude_m, tg.climb_mps) for tg in scenario.targets
    }
    plots = [m for m in messages if isinstance(m, RadarPlot)]
    assert len(plots) == 60
    for plot in plots:
        t = truth[(plot.target_id, plot.t_s)]
        h0, climb = heights[plot.target_id]
        e = enu(ecef(*off_map(t.x_m, t.y_m), ORIGIN[2] + h0 + climb * plot.t_s), site)
        r, theta, phi = cartesian_to_polar(e)
        assert plot.range_m == pytest.approx(r, abs=0.01)
        assert plot.bearing_rad == pytest.approx(theta, abs=1e-5)  # 10σ
        if elevation:
            assert plot.elevation_rad == pytest.approx(phi, abs=1e-5)
        else:
            assert plot.altitude_m == pytest.approx(h0 + climb * plot.t_s)


SITES = [(*ORIGIN[:2], 540.0), (48.95, 12.43, 620.0), (63.98, -22.6, 50.0)]


@pytest.mark.parametrize("site", SITES, ids=["at-origin", "150-km-out", "iceland"])
@pytest.mark.parametrize("kind", ["3d", "slant", "ground"])
def test_a_plot_to_400_km_lands_on_its_target_s_map_position(site, kind):
    """Each kind of plot of a target at FL350, 50 to 400 km from a geodetic site in four
    directions, lands on the target's map position to a millimetre (the flat projection in the
    site's axes was 40-520 m off from a site at the origin and 1-7.8 km from one 150 km out,
    its north 1.1° from the map's)."""
    origin = ORIGIN if site[0] < 60 else (64.13, -21.94, 30.0)
    sites = MapSites(
        geodetic_sites={"R1": site},
        gps_origin=origin,
        ground_range=["R1"] if kind == "ground" else [],
    )
    for d in (50e3, 200e3, 400e3):
        for azimuth in (10.0, 100.0, 200.0, 300.0):
            lat, lon = destination(site, azimuth, d)
            e = enu(ecef(lat, lon, FL350), site)
            r, theta, phi = cartesian_to_polar(e)
            plot = RadarPlot(
                sensor_id="R1",
                scan=0,
                plot_id=0,
                t_s=0.0,
                range_m=float(np.hypot(e[0], e[1]) if kind == "ground" else r),
                bearing_rad=theta,
                sigma_range_m=50.0,
                sigma_bearing_rad=1e-3,
                elevation_rad=phi if kind == "3d" else None,
                sigma_elevation_rad=1e-3 if kind == "3d" else None,
                altitude_m=FL350 - origin[2],
            )
            xy, _ = sites.measurement(plot)
            want = enu(ecef(lat, lon, origin[2]), origin)[:2]
            np.testing.assert_allclose(xy, want, rtol=0, atol=1e-3)


def test_the_correction_s_expected_plot_of_a_geodetic_fix_is_exact_at_400_km():
    """The registration's view of a fix (the site's ENU, then polar) against the closed forms,
    to 450 km and 15 km up: range to a micrometre, bearing and elevation to 1e-12 rad."""
    rng = np.random.default_rng(5)
    site = SITES[1]
    for _ in range(30):
        lat, lon = destination(site, rng.uniform(0, 360), rng.uniform(1e3, 450e3))
        h = rng.uniform(0.0, 15_000.0)
        got = cartesian_to_polar(
            Site(geodetic=site).local(geodetic_to_ecef(lat, lon, h), Frame.ECEF)
        )
        np.testing.assert_allclose(
            got, cartesian_to_polar(enu(ecef(lat, lon, h), site)), rtol=0, atol=1e-6
        )


def test_a_projected_plot_s_covariance_covers_its_error_at_400_km():
    """Monte Carlo through the projection of a 2-D radar's slant range at 400 km, its height from
    Mode C to 30 m: the mean NEES of 400 draws is 2 (χ², 2 dof, sd 0.1)."""
    rng = np.random.default_rng(11)
    site = SITES[1]
    sites = MapSites(geodetic_sites={"R1": site}, gps_origin=ORIGIN, sigma_altitude_m=30.0)
    lat, lon = destination(site, 290.0, 400e3)
    e = enu(ecef(lat, lon, FL350), site)
    r, theta, _ = cartesian_to_polar(e)
    want = enu(ecef(lat, lon, ORIGIN[2]), ORIGIN)[:2]
    nees = []
    for _ in range(400):
        plot = RadarPlot(
            sensor_id="R1",
            scan=0,
            plot_id=0,
            t_s=0.0,
            range_m=r + 50.0 * rng.standard_normal(),
            bearing_rad=theta + 1e-3 * rng.standard_normal(),
            sigma_range_m=50.0,
            sigma_bearing_rad=1e-3,
            altitude_m=FL350 - ORIGIN[2] + 30.0 * rng.standard_normal(),
        )
        xy, cov = sites.measurement(plot)
        err = xy - want
        nees.append(err @ np.linalg.solve(cov, err))
    assert 1.6 < np.mean(nees) < 2.4


def test_the_tracker_s_tracks_at_long_range_are_where_their_targets_fly_and_as_sure_as_they_say():
    """Raw plots of a 2-D radar 150 km from the map's origin (40 m, 0.5 mrad, Mode C) at
    200-365 km through the map and the tracker: each track's NEES (x, vx, y, vy) against the
    truth, over 8 seeds and the scans after the first five, is near 4 (3.6-3.8 over 48 seeds,
    as a flat scenario's; the flat projection in the site's axes, 1.0° from the map's, made it
    15 000-16 700, the tracks 3-6 km off)."""
    nees: list[float] = []
    for seed in range(8):
        scenario = long_range(
            {"noise": {"sigma_range_m": 40.0, "sigma_bearing_rad": 5e-4}},
            {"x_m": 100e3, "y_m": 110e3, "z_m": 40.0},
            mode_c=True,
        )
        settings = TrackerSettings.from_scenario(
            scenario, accel_sigma_mps2=1e-3
        )  # they fly straight
        engine = TrackerEngine(settings.engine_config())
        messages = feed(scenario, seed=seed)
        truth: dict[tuple[str | None, float], TruthState] = {
            (m.target_id, m.t_s): m for m in messages if isinstance(m, TruthState)
        }
        for m in messages:
            if not isinstance(m, RadarPlot):
                continue
            z, cov = settings.measurement(m)
            state = engine.on_measurement(m.sensor_id, "raw", m.scan, m.t_s, m.target_id, z, cov)
            if state is None or m.scan < 5:
                continue
            t = truth[(m.target_id, m.t_s)]
            err = np.array(
                [
                    state.x_m - t.x_m,
                    state.vx_mps - t.vx_mps,
                    state.y_m - t.y_m,
                    state.vy_mps - t.vy_mps,
                ]
            )
            nees.append(float(err @ np.linalg.solve(np.asarray(state.covariance), err)))
    assert 2.8 < np.mean(nees) < 5.2


def test_a_target_below_the_radar_s_horizon_has_no_plot():
    """A target at 3 km (above the ellipsoid; the origin is at 500 m) flying out from 200 to
    300 km of a 40 m antenna: seen to its 4/3-Earth
    horizon, √(2kR·40) + √(2kR·3000) = 251 km, and not beyond (the simulator plotted it through
    the Earth); one at FL350 beside it, its horizon 451 km, is seen throughout."""
    radius = 4 / 3 * 6_371_008.8
    horizon = np.sqrt(2 * radius * 40.0) + np.sqrt(2 * radius * 3000.0)
    scenario = Scenario.model_validate(
        {
            "steps": 60,
            "dt_s": 10.0,
            "targets": [
                {"id": "T1", "reference": True, "start_m": [0, 150e3], "altitude_m": 3000.0},
                {"id": "LOW", "start_m": [2e5, 0], "velocity_mps": [170, 0], "altitude_m": 2500.0},
                {
                    "id": "HIGH",
                    "start_m": [0, 2e5],
                    "velocity_mps": [0, 170],
                    "altitude_m": FL350 - 500,
                },
            ],
            "sensors": [{"id": "R1", "site": {"z_m": 40.0 - ORIGIN[2]}}],
            "feed": {"gps_origin": ORIGIN},
        }
    )
    plots = [m for m in feed(scenario, seed=2) if isinstance(m, RadarPlot)]
    low = [2e5 + 170 * p.t_s for p in plots if p.target_id == "LOW"]
    assert horizon == pytest.approx(251e3, abs=1e3)
    assert max(low) < horizon and max(low) > horizon - 2e3
    assert len([p for p in plots if p.target_id == "HIGH"]) == 60


def test_a_slant_range_that_cannot_meet_its_height_is_refused():
    """5 km of slant range cannot climb to 10 km: refused `out_of_range`, as the flat
    projection refuses a slant range shorter than the height."""
    from errxfer.schemas.codec import Refused

    sites = MapSites(geodetic_sites={"R1": SITES[1]}, gps_origin=ORIGIN)
    plot = RadarPlot(
        sensor_id="R1",
        scan=0,
        plot_id=0,
        t_s=0.0,
        range_m=5e3,
        bearing_rad=0.3,
        sigma_range_m=50.0,
        sigma_bearing_rad=1e-3,
        altitude_m=10_000.0,
    )
    with pytest.raises(Refused) as exc:
        sites.measurement(plot)
    assert exc.value.reason == "out_of_range"


@pytest.mark.parametrize("given", ["geodetic", "local"])
def test_a_local_fix_on_a_geodetic_map_reaches_a_site_s_own_frame(given):
    """A fix in the common frame of a `gps_origin` (its map) seen from a site 20 km east of the
    origin, given geodetically or by its map position: its ENU is the closed forms' (subtracting
    the site's map position put it in the map's axes, 3.5 mrad from the site's: 81 m of range,
    3.5 mrad of bearing and 7.9 mrad of elevation at 100 km), its velocity turned with it."""
    from errxfer.services.correction.settings import CorrectionSettings

    lat, lon = off_map(20e3, 0.0)
    site = (lat, lon, ORIGIN[2] + 40.0)
    where: dict[str, object] = {"gps_origin": ORIGIN}
    if given == "geodetic":
        where["geodetic_sites"] = {"R1": site}
    else:
        where["sites"] = {"R1": (20e3, 0.0, 40.0)}
    core = CorrectionSettings.model_validate(where).engine_config().site("R1")
    fix = np.array([20e3, 100e3, 10_000.0])
    point = ecef(*off_map(*fix[:2]), ORIGIN[2] + fix[2])
    np.testing.assert_allclose(core.local(fix, Frame.LOCAL), enu(point, site), rtol=0, atol=1e-6)
    ahead, behind = (ecef(*off_map(fix[0] + d, fix[1]), ORIGIN[2] + fix[2]) for d in (200, -200))
    v = core.local_velocity(np.array([200.0, 0.0, 0.0]), Frame.LOCAL, fix)
    np.testing.assert_allclose(v, (enu(ahead, site) - enu(behind, site)) / 2, rtol=0, atol=1e-4)
