"""Where the radars stand: the one sites setting the correction, the tracker, the viewer and the
demo share (settings -> core), and the one map projection of a plot and of a GPS fix.

Each service's settings inherit `Sites` (the tracker's and the viewer's through `MapSites`), so
a field reads the same from every env prefix and every command's flags. `scenario_sites` is the
one place a scenario's sites become settings.

A site is given in the common local frame (x, y[, z]: east, north, up, m), geodetically
(lat, lon, alt, WGS-84), or both. The map is the common local frame; a geodetic site without a
local position, and a geodetic GPS fix, are placed on it through `gps_origin`, the map origin's
WGS-84 position (`services.core.frames.geodetic_to_map`: east, north of the footprint in the
tangent plane at the origin, heights above the ellipsoid less the origin's).
A plot's map position is its site plus `services.core.geometry.ground_position` of the plot: a
3-D plot by its elevation, a 2-D plot of a sensor in `ground_range` as it is, and any other 2-D
plot as a slant range, projected to the ground with the target's height above the antenna: its
Mode C `altitude_m` (known to a corrected plot's own `sigma_altitude_m`, else to the setting
`sigma_altitude_m`) when the plot carries one, else
`default_altitude_m` (known to `sigma_default_altitude_m`), minus the site's height. The
covariance carries that height's uncertainty. A radar with a geodetic site on a map with a
`gps_origin` is projected exactly instead (`services.core.frames.plot_on_map`: its own ENU, the
ellipsoid, the heights above it), as the flat projection is 100 m to km off at 400 km.
"""

from __future__ import annotations

import functools
from typing import Annotated

import numpy as np
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from errxfer.schemas.codec import Refused
from errxfer.schemas.messages import CorrectedPlot, GpsFix, Identifier, RadarPlot
from errxfer.schemas.scenario import Scenario, SensorSpec
from errxfer.services.core.frames import Site, geodetic_to_map, map_to_geodetic, plot_on_map
from errxfer.services.core.geometry import diagonal_covariance, ground_position

Latitude = Annotated[float, Field(ge=-90, le=90)]
Longitude = Annotated[float, Field(ge=-180, le=180)]
Altitude = Annotated[float, Field(ge=-1.0e4, le=1.0e5)]
Geodetic = tuple[Latitude, Longitude, Altitude]


class Sites(BaseSettings):
    """Where each radar stands, what its range means and how high a target without a height is
    (each service's settings add their own env prefix)."""

    model_config = SettingsConfigDict(extra="forbid", frozen=True)

    sites: dict[Identifier, tuple[float, float] | tuple[float, float, float]] = Field(
        default_factory=dict,
        description=(
            "radar sites (x, y[, z]) in the common frame, m; others at (0, 0, 0) unless given"
            " geodetically; z, the antenna's height, enters a 2-D radar's slant range"
        ),
    )
    geodetic_sites: dict[Identifier, Geodetic] = Field(
        default_factory=dict,
        description=(
            "radar sites (lat_deg, lon_deg, alt_m), WGS-84: GPS fixes given geodetically are"
            " converted to each site's own east-north-up frame; on the map (with gps_origin)"
            " where no local site is given"
        ),
    )
    gps_origin: Geodetic | None = Field(
        default=None,
        description=(
            "WGS-84 (lat_deg, lon_deg, alt_m) of the common frame's origin: places geodetic GPS"
            " fixes, and geodetic sites without a local one, on the map"
        ),
    )
    ground_range: list[Identifier] = Field(
        default_factory=list,
        description=(
            "2-D sensors whose range is ground (horizontal) range; every other 2-D sensor's is"
            " slant range, as a real 2-D radar measures it"
        ),
    )
    default_altitude_m: float = Field(
        default=0.0,
        ge=-1.0e4,
        le=1.0e5,
        description=(
            "height (common frame, m) of a target, or a local GPS fix, that gives none, for a"
            " 2-D radar's slant range"
        ),
    )
    sigma_default_altitude_m: float = Field(
        default=0.0,
        ge=0,
        le=1.0e5,
        description="sigma of default_altitude_m, m (the spread of the targets' heights)",
    )

    def local_site(self, sensor_id: str) -> tuple[float, ...] | None:
        """The site in the common frame: as given, else its geodetic position on the map of
        `gps_origin`, else None (unknown locally)."""
        if sensor_id in self.sites:
            return self.sites[sensor_id]
        geodetic = self.geodetic_sites.get(sensor_id)
        if geodetic is None or self.gps_origin is None:
            return None
        return tuple(geodetic_to_map(*geodetic, self.gps_origin).tolist())

    def site(self, sensor_id: str) -> Site:
        """The core's site of a sensor (the common frame's origin when nothing is given). With a
        `gps_origin` the common frame is its map: a site given only locally stands where the map
        says (`map_to_geodetic`), and every site takes the map's fixes through WGS-84."""
        local, geodetic = self.local_site(sensor_id), self.geodetic_sites.get(sensor_id)
        origin = self.gps_origin
        if origin is None:
            return Site() if local is None and geodetic is None else Site(local, geodetic)
        if geodetic is None:
            geodetic = _on_the_earth(local or (0.0, 0.0, 0.0), origin)
        return Site(local or (0.0, 0.0, 0.0), geodetic, origin)

    def core_sites(self) -> dict[str, Site]:
        """Every sensor given a site, as the core's sites."""
        return {s: self.site(s) for s in self.sites.keys() | self.geodetic_sites.keys()}

    def map_site_m(self, sensor_id: str) -> np.ndarray:
        """The site (x, y, z) on the map, m: (0, 0, 0) when not known locally."""
        site = np.zeros(3)
        given = self.local_site(sensor_id) or ()
        site[: len(given)] = given
        return site

    def fix_xy(self, fix: GpsFix) -> tuple[float, float]:
        """A fix on the map; a geodetic one through `gps_origin` (refused, `no_origin`, without)."""
        if fix.x_m is not None and fix.y_m is not None:
            return fix.x_m, fix.y_m
        if self.gps_origin is None:
            raise Refused("no_origin", "a geodetic GPS fix, and no gps_origin to draw it from")
        assert fix.lat_deg is not None
        assert fix.lon_deg is not None
        assert fix.alt_m is not None
        east, north, _ = geodetic_to_map(fix.lat_deg, fix.lon_deg, fix.alt_m, self.gps_origin)
        return float(east), float(north)


@functools.lru_cache(maxsize=4096)
def _on_the_earth(
    local: tuple[float, ...], origin: tuple[float, float, float]
) -> tuple[float, float, float]:
    """A site's map position (x, y[, z]) -> its WGS-84 position (`map_to_geodetic`), made once
    for each site (a plot's projection asks for it)."""
    given = np.zeros(3)
    given[: len(local)] = local
    lat, lon, alt = map_to_geodetic(given, origin).tolist()
    return (lat, lon, alt)


class MapSites(Sites):
    """`Sites` and the one projection of a plot onto the map, for the tracker and the viewer."""

    sigma_altitude_m: float = Field(
        default=30.0,
        ge=0,
        le=1.0e4,
        description=(
            "sigma of a plot's altitude_m, m (Mode C: 100 ft steps, pressure against geometric"
            " height)"
        ),
    )

    def measurement(self, plot: RadarPlot | CorrectedPlot) -> tuple[np.ndarray, np.ndarray]:
        """A plot as a horizontal position and its covariance in the common frame: the radar's
        own covariance for a raw plot, the corrected covariance for a corrected one."""
        if isinstance(plot, RadarPlot):
            sigmas = [plot.sigma_range_m, plot.sigma_bearing_rad]
            if plot.sigma_elevation_rad is not None:
                sigmas.append(plot.sigma_elevation_rad)
            cov = diagonal_covariance(np.square(sigmas))
        else:
            cov = np.asarray(plot.covariance)
        site = self.map_site_m(plot.sensor_id)
        if plot.altitude_m is None:
            altitude, sigma = self.default_altitude_m, self.sigma_default_altitude_m
        else:  # a corrected Mode C has its own sigma (`core.altitude`)
            altitude = plot.altitude_m
            own = plot.sigma_altitude_m if isinstance(plot, CorrectedPlot) else None
            sigma = self.sigma_altitude_m if own is None else own
        geodetic = self.site(plot.sensor_id).geodetic
        slant = plot.sensor_id not in self.ground_range
        try:
            if geodetic is not None and self.gps_origin is not None:
                return plot_on_map(
                    geodetic,
                    self.gps_origin,
                    plot.range_m,
                    plot.bearing_rad,
                    plot.elevation_rad,
                    cov,
                    height_m=altitude,
                    sigma_height_m=sigma,
                    slant=slant,
                )
            xy, cov_xy = ground_position(
                plot.range_m,
                plot.bearing_rad,
                plot.elevation_rad,
                cov,
                height_m=altitude - site[2],
                sigma_height_m=sigma,
                slant=slant,
            )
        except ValueError as exc:
            raise Refused("out_of_range", str(exc)) from None
        return xy + site[:2], cov_xy


def scenario_sites(scenario: Scenario) -> dict[str, object]:
    """A scenario's sites as `Sites` fields: each radar's local site, and, for a scenario whose
    GPS speaks WGS-84 (`feed.gps_origin`), the map origin and each site on its tangent plane."""
    values: dict[str, object] = {
        "sites": {s.id: (s.site.x_m, s.site.y_m, s.site.z_m) for s in scenario.sensor_specs}
    }
    origin = scenario.feed.gps_origin
    if origin is not None:
        values["gps_origin"] = origin
        values["geodetic_sites"] = {s.id: geodetic_site(scenario, s) for s in scenario.sensor_specs}
    return values


def geodetic_site(scenario: Scenario, sensor: SensorSpec) -> tuple[float, float, float]:
    """A radar's WGS-84 position, its local site read on the map of `gps_origin`."""
    assert scenario.feed.gps_origin is not None
    s = sensor.site
    lat, lon, alt = map_to_geodetic([s.x_m, s.y_m, s.z_m], scenario.feed.gps_origin).tolist()
    return (lat, lon, alt)
