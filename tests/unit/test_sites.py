"""One sites setting: the correction, the tracker and the viewer, given the same sites, place a
radar and its plots at the same point of the map, and every command reads the same flags."""

from __future__ import annotations

from typing import Any

import numpy as np
import pymap3d
import pytest

from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.tracker.service import TrackerSettings
from errxfer.services.viewer.service import ViewerSettings

ORIGIN = (52.0, 4.5, 10.0)
R1 = (52.1, 4.6, 40.0)  # given geodetically only: on the map through the origin
R2 = (-3000.0, 1500.0, 25.0)
SITES: dict[str, Any] = {
    "sites": {"R2": R2},
    "geodetic_sites": {"R1": R1},
    "gps_origin": ORIGIN,
    "ground_range": ["R1", "R2"],
}


def _plot(sensor: str, range_m: float, bearing_rad: float) -> RadarPlot:
    return RadarPlot(
        sensor_id=sensor,
        scan=1,
        plot_id=0,
        t_s=0.0,
        range_m=range_m,
        bearing_rad=bearing_rad,
        sigma_range_m=10.0,
        sigma_bearing_rad=0.001,
    )


def on_map(lat: float, lon: float, alt: float) -> np.ndarray:
    """The map of ORIGIN (independent of services.core.frames): east, north of the footprint at
    the origin's height in its tangent plane, the height above the origin's."""
    east, north, _ = pymap3d.geodetic2enu(lat, lon, ORIGIN[2], *ORIGIN)
    return np.array([east, north, alt - ORIGIN[2]])


def off_map(x: float, y: float, h: float) -> tuple[float, float, float]:
    """The WGS-84 point of a map position, by fixed point on `on_map`."""
    lat, lon, _ = pymap3d.enu2geodetic(x, y, 0.0, *ORIGIN)
    for _ in range(8):
        east, north, _ = on_map(lat, lon, 0.0)
        lat, lon, _ = pymap3d.enu2geodetic(x - east, y - north, 0.0, lat, lon, ORIGIN[2])
        lat, lon = float(lat), float(lon)
    return lat, lon, ORIGIN[2] + h


def ground_point(
    site: tuple[float, float, float], ground_m: float, bearing_rad: float, height_m: float
) -> np.ndarray:
    """The map position of the point `ground_m` from a site across its own tangent plane, at
    the bearing, at a height above the ellipsoid: the site's up solved for by fixed point."""
    up = 0.0
    for _ in range(6):
        point = pymap3d.enu2geodetic(
            ground_m * np.cos(bearing_rad), ground_m * np.sin(bearing_rad), up, *site
        )
        up -= point[2] - height_m
    return on_map(*point)[:2]


def test_the_correction_tracker_and_viewer_agree_on_a_plot_s_map_position():
    correction = CorrectionSettings(**SITES).engine_config()
    tracker, viewer = TrackerSettings(**SITES), ViewerSettings(**SITES)
    for sensor, site in (("R1", on_map(*R1)), ("R2", np.array(R2))):
        engine_site = correction.site(sensor).local_m
        assert engine_site is not None
        np.testing.assert_allclose(engine_site, site, atol=1e-6)
        plot = _plot(sensor, 8000.0, 0.7)
        # in its own axes (R1's 1.4 mrad from the map's), at the origin's height
        where = R1 if sensor == "R1" else off_map(*R2)
        want = ground_point(where, 8000.0, 0.7, ORIGIN[2])
        for settings in (tracker, viewer):
            np.testing.assert_allclose(settings.measurement(plot)[0], want, atol=1e-6)
    assert correction.site("R1").geodetic == R1


def test_a_geodetic_fix_is_drawn_through_the_origin_and_refused_without_one():
    lat, lon, alt = pymap3d.enu2geodetic(1200.0, -800.0, 300.0, *ORIGIN)
    fix = GpsFix(target_id="T1", t_s=0.0, sigma_m=5.0, lat_deg=lat, lon_deg=lon, alt_m=alt)
    xy = tuple(on_map(lat, lon, alt)[:2])  # its footprint's: 7 cm in from the tangent plane's
    assert ViewerSettings(**SITES).fix_xy(fix) == pytest.approx(xy, abs=1e-6)
    with pytest.raises(Exception, match="no_origin"):
        ViewerSettings().fix_xy(fix)


def test_every_command_reads_the_same_site_flags():
    from errxfer.services.cli import (
        build_parser,
        correction_settings,
        tracker_settings,
        viewer_settings,
    )

    flags = [
        "--site",
        "R2=-3000,1500,25",
        "--geodetic-site",
        "R1=52.1,4.6,40",
        "--gps-origin",
        "52",
        "4.5",
        "10",
        "--ground-range",
        "R1",
        "--ground-range",
        "R2",
    ]
    parse = build_parser().parse_args
    got = [
        correction_settings(parse(["correct", *flags])),
        tracker_settings(parse(["track", *flags])),
        viewer_settings(parse(["view", *flags])),
    ]
    fields = ("sites", "geodetic_sites", "gps_origin", "ground_range")
    for settings in got:
        assert {f: getattr(settings, f) for f in fields} == {
            "sites": {"R2": (-3000.0, 1500.0, 25.0)},
            "geodetic_sites": {"R1": R1},
            "gps_origin": ORIGIN,
            "ground_range": ["R1", "R2"],
        }
