"""Plots on the map: the one projection the tracker and the viewer share (settings -> core).

A plot's horizontal position in the common frame is its radar's site plus
`services.core.geometry.ground_position` of the plot: a 3-D plot by its elevation, a 2-D plot of a
sensor in `ground_range` as it is, and any other 2-D plot as a slant range, projected to the
ground with the target's height above the antenna: its Mode C `altitude_m` (known to
`sigma_altitude_m`) when the plot carries one, else `default_altitude_m` (known to
`sigma_default_altitude_m`), minus the site's height. The covariance carries that height's
uncertainty.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from schemas.codec import Refused
from schemas.messages import CorrectedPlot, Identifier, RadarPlot
from services.core.geometry import diagonal_covariance, ground_position


class MapSettings(BaseSettings):
    """Where each radar stands and what its range means: the fields every map consumer shares
    (each consumer's settings add their own env prefix)."""

    model_config = SettingsConfigDict(extra="ignore", frozen=True)

    sites: dict[Identifier, tuple[float, float] | tuple[float, float, float]] = Field(
        default_factory=dict,
        description=(
            "radar sites (x, y[, z]) in the common frame, m; others at (0, 0, 0); z, the"
            " antenna's height, enters a 2-D radar's slant range"
        ),
    )
    ground_range: list[Identifier] = Field(
        default_factory=list,
        description="2-D sensors whose range is ground range; every other 2-D sensor's is slant",
    )
    default_altitude_m: float = Field(
        default=0.0,
        ge=-1.0e4,
        le=1.0e5,
        description="a target's height (common frame, m) when its 2-D plot carries no altitude",
    )
    sigma_default_altitude_m: float = Field(
        default=0.0,
        ge=0,
        le=1.0e5,
        description="sigma of default_altitude_m, m (the spread of the targets' heights)",
    )
    sigma_altitude_m: float = Field(
        default=30.0,
        ge=0,
        le=1.0e4,
        description=(
            "sigma of a plot's altitude_m, m (Mode C: 100 ft steps, pressure against geometric"
            " height)"
        ),
    )

    def site(self, sensor_id: str) -> np.ndarray:
        site = np.zeros(3)
        given = self.sites.get(sensor_id, ())
        site[: len(given)] = given
        return site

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
        site = self.site(plot.sensor_id)
        if plot.altitude_m is None:
            altitude, sigma = self.default_altitude_m, self.sigma_default_altitude_m
        else:
            altitude, sigma = plot.altitude_m, self.sigma_altitude_m
        try:
            xy, cov_xy = ground_position(
                plot.range_m,
                plot.bearing_rad,
                plot.elevation_rad,
                cov,
                height_m=altitude - site[2],
                sigma_height_m=sigma,
                slant=plot.sensor_id not in self.ground_range,
            )
        except ValueError as exc:
            raise Refused("out_of_range", str(exc)) from None
        return xy + site[:2], cov_xy
