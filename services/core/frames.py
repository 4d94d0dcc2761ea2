"""Frames and feed conventions, converted at the edge so the rest of the core keeps one of each.

Positions: the core works in a radar's local frame, east-north-up (x east, y north, z up, metres,
origin at the radar). A GPS fix arrives either in the range's common local frame (x, y[, z]; a
site is then a point of that frame, its axes the frame's) or as WGS-84 latitude, longitude and
height, which `geodetic_to_ecef` puts in Earth-centred Earth-fixed coordinates (linear, so fixes
interpolate there) and `Site.local` turns into the site's own ENU. The geodesy is pymap3d's.

Angles: the core's bearing is counter-clockwise from east, in radians, in (-π, π]; elevation is
up from the horizontal plane. Radar feeds often give azimuth clockwise from north, often in
degrees: `to_bearing` and `from_bearing` convert either way for each `AzimuthConvention`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from errxfer.services.core.geometry import wrap_angle

Array = NDArray[np.float64]


class Frame(StrEnum):
    LOCAL = "local"  # the range's common local frame: x east, y north, z up, metres
    ECEF = "ecef"  # WGS-84 Earth-centred, Earth-fixed, metres


def geodetic_to_ecef(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> Array:
    """WGS-84 (latitude, longitude in degrees, height above the ellipsoid in m) -> ECEF (..., 3)."""
    return np.stack(pymap3d.geodetic2ecef(lat_deg, lon_deg, alt_m), axis=-1).astype(np.float64)


def geodetic_to_local(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: tuple[float, float, float]
) -> Array:
    """WGS-84 (lat, lon in degrees, height in m) -> east-north-up (..., 3) of the tangent plane at
    a geodetic origin: `geodetic_to_ecef`, then `Site.local` of a site standing at the origin."""
    return Site(geodetic=origin).local(geodetic_to_ecef(lat_deg, lon_deg, alt_m), Frame.ECEF)


def local_to_geodetic(enu_m: ArrayLike, origin: tuple[float, float, float]) -> Array:
    """East-north-up (..., 3) of the tangent plane at a geodetic origin -> (lat, lon, alt)."""
    p = np.asarray(enu_m, dtype=np.float64)
    out = pymap3d.enu2geodetic(p[..., 0], p[..., 1], p[..., 2], *origin)
    return np.stack(out, axis=-1).astype(np.float64)


@dataclass(frozen=True)
class Site:
    """Where a radar stands: in the common local frame, geodetically, or both.

    `local_m` is (x, y) or (x, y, z) in the common frame; `geodetic` is (lat_deg, lon_deg, alt_m).
    A fix is usable for the site only in a frame the site is given in.
    """

    local_m: tuple[float, ...] | None = (0.0, 0.0, 0.0)
    geodetic: tuple[float, float, float] | None = None
    # local_m as (x, y, z), z 0 when not given: what `local` subtracts, made once
    _origin: Array | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.local_m is None and self.geodetic is None:
            raise ValueError("give the site locally, geodetically, or both")
        if self.local_m is not None and len(self.local_m) not in (2, 3):
            raise ValueError(f"a local site is (x, y) or (x, y, z), got {self.local_m}")
        if self.local_m is not None:
            origin = np.zeros(3)
            origin[: len(self.local_m)] = self.local_m
            origin.flags.writeable = False
            object.__setattr__(self, "_origin", origin)

    def local(self, position: ArrayLike, frame: Frame) -> Array:
        """A position (..., 3) in `frame` -> the site's ENU (..., 3)."""
        p = np.asarray(position, dtype=np.float64)
        if frame is Frame.ECEF:
            if self.geodetic is None:
                raise ValueError("a geodetic fix needs the site's geodetic position")
            lat, lon, alt = self.geodetic
            enu = pymap3d.ecef2enu(p[..., 0], p[..., 1], p[..., 2], lat, lon, alt)
            return np.stack(enu, axis=-1).astype(np.float64)
        if self._origin is None:
            raise ValueError("a fix in the local frame needs the site's local position")
        return p - self._origin

    def local_velocity(self, v: ArrayLike, frame: Frame) -> Array:
        """A velocity (..., 3) in `frame` -> the site's ENU axes."""
        u = np.asarray(v, dtype=np.float64)
        if frame is not Frame.ECEF:
            return u
        if self.geodetic is None:
            raise ValueError("a geodetic fix needs the site's geodetic position")
        lat, lon, _ = self.geodetic
        enu = pymap3d.ecef2enuv(u[..., 0], u[..., 1], u[..., 2], lat, lon)
        return np.stack(enu, axis=-1).astype(np.float64)


ORIGIN = Site()  # a radar at the common frame's origin


class AzimuthConvention(StrEnum):
    EAST_CCW_RAD = "east_ccw_rad"  # the core's: counter-clockwise from east, radians
    EAST_CCW_DEG = "east_ccw_deg"
    NORTH_CW_RAD = "north_cw_rad"  # the usual radar azimuth: clockwise from north
    NORTH_CW_DEG = "north_cw_deg"

    @property
    def degrees(self) -> bool:
        return self.value.endswith("_deg")

    @property
    def from_north(self) -> bool:
        return self.value.startswith("north")


def to_bearing(azimuth: ArrayLike, convention: AzimuthConvention) -> Array:
    """A feed's azimuth -> the core's bearing (CCW from east, rad, in (-π, π])."""
    a = np.asarray(azimuth, dtype=np.float64)
    a = np.radians(a) if convention.degrees else a
    return wrap_angle(np.pi / 2 - a if convention.from_north else a)


def from_bearing(bearing_rad: ArrayLike, convention: AzimuthConvention) -> Array:
    """The core's bearing -> a feed's azimuth, in [0, 360) degrees or [0, 2π) radians."""
    b = np.asarray(bearing_rad, dtype=np.float64)
    a = np.mod(np.pi / 2 - b if convention.from_north else b, 2 * np.pi)
    return np.degrees(a) if convention.degrees else a


def sigma_to_rad(sigma: ArrayLike, convention: AzimuthConvention) -> Array:
    """An azimuth sigma in the feed's unit -> radians (the direction does not matter)."""
    s = np.asarray(sigma, dtype=np.float64)
    return np.radians(s) if convention.degrees else s


def offset_from_bearing(offset_rad: ArrayLike, convention: AzimuthConvention) -> Array:
    """A bearing offset (or its sigma, with `abs`) -> the same offset in a feed's convention: a
    difference of angles, so only the direction and the unit change (-δθ clockwise from north,
    in degrees for a _deg convention), not the origin: +0.08° clockwise is -0.0014 rad."""
    d = np.asarray(offset_rad, dtype=np.float64)
    d = -d if convention.from_north else d
    return np.degrees(d) if convention.degrees else d
