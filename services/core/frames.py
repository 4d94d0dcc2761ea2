"""Frames and feed conventions, converted at the edge so the rest of the core keeps one of each.

Positions: the core works in a radar's local frame, east-north-up (x east, y north, z up, metres,
origin at the radar). A GPS fix arrives either in the range's common local frame (x, y[, z]; a
site is then a point of that frame, its axes the frame's) or as WGS-84 latitude, longitude and
height, which `geodetic_to_ecef` puts in Earth-centred Earth-fixed coordinates (linear, so fixes
interpolate there) and `Site.local` turns into the site's own ENU. The geodesy is pymap3d's, but for
`ecef_to_geodetic`, in closed form.

The map: with a geodetic origin (lat₀, lon₀, h₀), the common frame is the map of `geodetic_to_map`:
a point's (x, y) are the east and north, in the tangent plane at the origin, of its footprint (the
point of its own latitude and longitude at the origin's height h₀), and its height is h - h₀ above
the ellipsoid. Near the origin it is the tangent plane's ENU; far out a height is a height above
the ellipsoid at every range (the tangent plane rises d²/2R above it, 12.5 km at 400 km) and a
target's map position does not move with its height (its own east-north in the tangent plane moves
out by h·d/R, 670 m at 10.7 km and 400 km). `map_to_geodetic` is the inverse, and `plot_on_map`
puts a radar's plot there exactly (straight-line propagation: no refraction model, see its
docstring).

Angles: the core's bearing is counter-clockwise from east, in radians, in (-π, π]; elevation is
up from the horizontal plane. Radar feeds often give azimuth clockwise from north, often in
degrees: `to_bearing` and `from_bearing` convert either way for each `AzimuthConvention`.
"""

from __future__ import annotations

from collections.abc import Callable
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


WGS84_A_M = 6_378_137.0  # the ellipsoid's semi-major axis
WGS84_E2 = (1 / 298.257223563) * (2 - 1 / 298.257223563)  # its eccentricity squared, f(2 - f)


def ecef_to_geodetic(p_m: ArrayLike) -> tuple[Array, Array, Array]:
    """ECEF (..., 3) -> WGS-84 latitude, longitude (degrees) and height above the ellipsoid (m),
    in closed form (Vermeille 2002, "Direct transformation from geocentric coordinates to
    geodetic coordinates", J. Geodesy 76): with ρ² = x² + y², p = ρ²/a², q = (1 - e²)z²/a²,
    r = (p + q - e⁴)/6, s = e⁴pq/(4r³), t = ∛(1 + s + √(s(2 + s))), u = r(1 + t + 1/t),
    v = √(u² + e⁴q), w = e²(u + v - q)/(2v), k = √(u + v + w²) - w, D = kρ/(k + e²):

        φ = 2·atan2(z, D + √(D² + z²)),   h = (k + e² - 1)/k · √(D² + z²),   λ = atan2(y, x).

    Exact for every point outside a small region about the Earth's centre (r > 0): about 1e-14°
    and 1e-8 m here, where an iteration stopped early is centimetres off; and in some twenty array
    operations, for the curves `_at_height` walks along."""
    p = np.asarray(p_m, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rho2 = x * x + y * y
    e4 = WGS84_E2 * WGS84_E2
    pp, q = rho2 / WGS84_A_M**2, (1 - WGS84_E2) * z * z / WGS84_A_M**2
    r = (pp + q - e4) / 6
    s = e4 * pp * q / (4 * r**3)
    t = np.cbrt(1 + s + np.sqrt(s * (2 + s)))
    u = r * (1 + t + 1 / t)
    v = np.sqrt(u * u + e4 * q)
    w = WGS84_E2 * (u + v - q) / (2 * v)
    k = np.sqrt(u + v + w * w) - w
    d = k * np.sqrt(rho2) / (k + WGS84_E2)
    hyp = np.sqrt(d * d + z * z)
    lat = np.degrees(2 * np.arctan2(z, d + hyp))
    return lat, np.degrees(np.arctan2(y, x)), (k + WGS84_E2 - 1) / k * hyp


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


NEWTON_STEPS = 2  # `_at_height`, from a sphere's answer (40 m off at 400 km) to 1e-9 m
MEAN_RADIUS_M = 6_371_008.8  # WGS-84's mean radius


def _normal(lat_deg: ArrayLike, lon_deg: ArrayLike) -> Array:
    """The ellipsoid's outward unit normal (..., 3) in ECEF at a geodetic latitude, longitude."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    return np.stack(
        [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat) + 0 * lon], axis=-1
    )


def _enu_axes(lat_deg: float, lon_deg: float) -> Array:
    """Rows: the east, north and up unit vectors in ECEF at a geodetic latitude, longitude."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    return np.array(
        [
            [-np.sin(lon), np.cos(lon), 0.0],
            [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)],
        ]
    )


def _at_height(
    point: Callable[[Array], Array],
    tangent: Callable[[Array], Array],
    start: Array,
    height: ArrayLike,
) -> tuple[Array, Array, Array, Array]:
    """The point (..., 3), ECEF, of a curve `point`(s) at the ellipsoidal `height`, and its
    latitude, longitude and height: Newton on f(s) = h(point(s)) - height, f'(s) = n·tangent(s)
    (n the ellipsoid's normal there, the height's gradient), from `start`. f is nearly linear
    (f' the cosine of the small angle between the curve and the normal; f'' about γ/R, γ the
    angle from the curve's start), so each step takes an error e to about γe²/R: from 40 m
    at 400 km, 5e-8 m after one step and rounding (1e-9 m) after two, to 1200 km. Raises
    ValueError where the curve does not reach the height."""
    s, height = np.asarray(start, dtype=np.float64), np.asarray(height, dtype=np.float64)
    for step in range(NEWTON_STEPS + 1):
        p = point(s)
        lat, lon, alt = ecef_to_geodetic(p)
        if step < NEWTON_STEPS:
            s = s - (alt - height) / np.sum(_normal(lat, lon) * tangent(s), axis=-1)
    if not np.all(np.abs(alt - height) < 1e-3):
        raise ValueError(f"no point of the line of sight at height {np.max(height):.0f} m")
    return p, lat, lon, alt


def _footprint_on_map(foot_ecef: Array, origin: tuple[float, float, float]) -> Array:
    """A footprint (a point at the origin's height), ECEF (..., 3) -> its map (x, y) (..., 2):
    its east and north in the tangent plane at the origin."""
    return (foot_ecef - geodetic_to_ecef(*origin)) @ _enu_axes(origin[0], origin[1])[:2].T


def geodetic_to_map(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: tuple[float, float, float]
) -> Array:
    """WGS-84 (lat, lon in degrees, height in m) -> the map (x, y, h) (..., 3) of a geodetic
    origin (module docstring): (x, y) the east, north of the footprint (lat, lon, h₀) in the
    tangent plane at the origin, h the height above the origin's, h - h₀."""
    lat, lon, alt = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (lat_deg, lon_deg, alt_m))
    )
    foot = geodetic_to_ecef(lat, lon, np.full(alt.shape, origin[2]))
    return np.concatenate([_footprint_on_map(foot, origin), (alt - origin[2])[..., None]], axis=-1)


def map_to_geodetic(xyh_m: ArrayLike, origin: tuple[float, float, float]) -> Array:
    """The map (x, y, h) (..., 3) of a geodetic origin -> WGS-84 (lat, lon, alt) (..., 3): the
    footprint is the point of the tangent plane's vertical at (x, y) at the origin's height h₀
    (`_at_height` along that vertical, from where a sphere of the mean radius meets it), and the
    point is h above it, at h₀ + h."""
    p = np.asarray(xyh_m, dtype=np.float64)
    axes, o = _enu_axes(origin[0], origin[1]), geodetic_to_ecef(*origin)
    plane = o + p[..., :1] * axes[0] + p[..., 1:2] * axes[1]
    radius = MEAN_RADIUS_M + origin[2]
    drop = np.sqrt(np.maximum(radius**2 - p[..., 0] ** 2 - p[..., 1] ** 2, 0.0)) - radius

    def vertical(z: Array) -> Array:
        return plane + z[..., None] * axes[2]

    _, lat, lon, _ = _at_height(vertical, lambda z: axes[2], drop, origin[2])
    return np.stack([lat, lon, origin[2] + p[..., 2]], axis=-1).astype(np.float64)


# central-difference steps of a plot's (range m, bearing rad, elevation rad or height m): their
# truncation errors (the step² times a third derivative) and rounding (1e-9 m over the step) both
# below 1e-6 of the derivative at 1 km to 1000 km
STEPS = np.array([1.0, 1e-6, 1e-6])
STEPS_2D = np.array([1.0, 1e-6, 1.0])


def _plot_points(
    site: tuple[float, float, float],
    origin: tuple[float, float, float],
    q: Array,
    mode: str,
) -> Array:
    """Plots q (..., 3) of a radar at a geodetic site -> their map (x, y) (..., 2). q is
    (r, θ, φ) for `mode` "3d", else (r, θ, h) with h the target's map height: "slant" r the
    slant range (the elevation φ solved for: `_at_height` along the circle of radius r in the
    vertical plane of bearing θ), "ground" r the site's horizontal range (the height solved for
    along the site's vertical at that ground point)."""
    axes, s = _enu_axes(site[0], site[1]), geodetic_to_ecef(*site)
    radius = MEAN_RADIUS_M + site[2]  # a sphere's answer to start Newton from
    r, theta = q[..., 0], q[..., 1]
    c, si = np.cos(theta)[..., None], np.sin(theta)[..., None]
    level = c * axes[0] + si * axes[1]  # the bearing's horizontal unit vector, ECEF
    if mode == "3d":
        phi = q[..., 2][..., None]
        p = s + r[..., None] * (np.cos(phi) * level + np.sin(phi) * axes[2])
    else:
        height = origin[2] + q[..., 2]
        if mode == "slant":
            sin_phi = ((radius + height - site[2]) ** 2 - radius**2 - r**2) / (2 * r * radius)
            if not np.all(np.abs(sin_phi) < 1.0):
                raise ValueError(f"slant range {r[0]:.0f} m does not reach {height[0]:.0f} m up")

            def circle(phi: Array) -> Array:
                ph = phi[..., None]
                return s + r[..., None] * (np.cos(ph) * level + np.sin(ph) * axes[2])

            def along(phi: Array) -> Array:
                ph = phi[..., None]
                return r[..., None] * (np.cos(ph) * axes[2] - np.sin(ph) * level)

            p, lat, lon, alt = _at_height(circle, along, np.arcsin(sin_phi), height)
        else:
            ground = s + r[..., None] * level
            p, lat, lon, alt = _at_height(
                lambda z: ground + z[..., None] * axes[2],
                lambda z: axes[2],
                height - site[2] - r**2 / (2 * radius),
                height,
            )
    if mode == "3d":
        lat, lon, alt = ecef_to_geodetic(p)
    # a height is along the normal: the footprint is that far below the point
    return _footprint_on_map(p - (alt - origin[2])[..., None] * _normal(lat, lon), origin)


def plot_on_map(
    site: tuple[float, float, float],
    origin: tuple[float, float, float],
    range_m: float,
    bearing_rad: float,
    elevation_rad: float | None,
    covariance: ArrayLike,
    height_m: float = 0.0,
    sigma_height_m: float = 0.0,
    slant: bool = True,
) -> tuple[Array, Array]:
    """A plot of a radar at a geodetic `site` -> its map position (x, y) and covariance, exactly:
    the geodetic counterpart of `geometry.ground_position` (same arguments, but `height_m` the
    target's map height, above the origin's, not above the antenna).

    The point: a 3-D plot's is the site's ENU r·(cos φ cos θ, cos φ sin θ, sin φ); a 2-D plot's is
    the point of its bearing's vertical half-plane at its slant range (or the site's horizontal
    range, `slant` False) and at the target's height above the ellipsoid (`_plot_points`). The
    covariance: P = J·P_q·Jᵀ + 2·b·bᵀ·σ_h⁴ for q = (r, θ, φ), or (r, θ, h) with σ_h² beside the
    plot's 2x2, J = ∂(x, y)/∂q and b = ½·∂²(x, y)/∂h² by central differences (the maps are
    implicit; `STEPS`); the last term is the second order of the ground range in the height, as in
    `ground_position`.

    The line of sight is straight. The 4/3-Earth refraction model would bend it: it changes a
    3-D radar's elevation of a target by about d/(8R) (8 mrad at 400 km, 3 km of height) but a
    slant range's length only by d³/(24·(4R)²), 4 m at 400 km, below any radar's range sigma, so
    a 2-D radar's ground position, all the tracker and viewer take, holds without it; the
    simulated radars and the correction's expected plot of a GPS fix are straight-line too, so
    an elevation measured through a refracting atmosphere is a bias the references carry.
    """
    p = np.asarray(covariance, dtype=np.float64)
    if elevation_rad is not None:
        q0, steps, mode = np.array([range_m, bearing_rad, elevation_rad]), STEPS, "3d"
        p_q = p
    else:
        q0, steps, mode = (
            np.array([range_m, bearing_rad, height_m]),
            STEPS_2D,
            "slant" if slant else "ground",
        )
        p_q = np.zeros((3, 3))
        p_q[:2, :2], p_q[2, 2] = p, sigma_height_m**2
    q = np.concatenate([q0[None], q0 + np.diag(steps), q0 - np.diag(steps)])
    xy = _plot_points(site, origin, q, mode)
    j = (xy[1:4] - xy[4:7]).T / (2 * steps)
    cov = j @ p_q @ j.T
    if elevation_rad is None:
        b = (xy[3] + xy[6] - 2 * xy[0]) / (2 * steps[2] ** 2)
        cov = cov + 2 * np.outer(b, b) * sigma_height_m**4
    return xy[0], cov


REFRACTION_K = 4.0 / 3.0  # the standard atmosphere's rays: straight over an Earth 4/3 as large


def beyond_horizon(
    site: tuple[float, float, float],
    lat_deg: ArrayLike,
    lon_deg: ArrayLike,
    alt_m: ArrayLike,
    k: float = REFRACTION_K,
) -> NDArray[np.bool_]:
    """Whether points are hidden from a radar at a geodetic site by the Earth's bulge. On the
    effective sphere of radius kR (the 4/3 Earth: the atmosphere bends a ray down by 1/4 of the
    Earth's curvature, the same as straight rays over an Earth 4/3 as large) a point a central
    angle γ from the site (between their normals; the ground distance Rγ is kept, so the
    effective sphere's angle is γ/k) is seen while

        γ/k ≤ acos(kR/(kR + h_s)) + acos(kR/(kR + h_t)),

    each term a height's horizon: a 40 m antenna sees FL350 out to 451 km and 3 km to 251 km
    (straight rays, k = 1: 391 and 218 km). Heights above the ellipsoid (below 0 taken as 0)."""
    radius = k * MEAN_RADIUS_M
    lat, lon, alt = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (lat_deg, lon_deg, alt_m))
    )
    cos_gamma = np.sum(_normal(lat, lon) * _normal(site[0], site[1]), axis=-1)
    gamma = np.arccos(np.clip(cos_gamma, -1.0, 1.0))

    def reach(h: ArrayLike) -> Array:
        return np.arccos(radius / (radius + np.maximum(h, 0.0)))

    return np.asarray(gamma / k > reach(site[2]) + reach(alt))


@dataclass(frozen=True)
class Site:
    """Where a radar stands: in the common local frame, geodetically, or both.

    `local_m` is (x, y) or (x, y, z) in the common frame; `geodetic` is (lat_deg, lon_deg, alt_m).
    A fix is usable for the site only in a frame the site is given in. With `map_origin` (the
    common frame's geodetic origin: the common frame is then its map, `geodetic_to_map`) and
    `geodetic`, a local fix reaches the site's ENU through the map and WGS-84, not by
    subtracting `local_m`: the site's north is Δλ·sin φ from the map's (3.5 mrad 20 km east of an
    origin at 48°N) and its horizontal plane tilts from the map's by its distance over R.
    """

    local_m: tuple[float, ...] | None = (0.0, 0.0, 0.0)
    geodetic: tuple[float, float, float] | None = None
    map_origin: tuple[float, float, float] | None = None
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
        if self.map_origin is not None and self.geodetic is not None:
            # an unknown height (NaN) stays unknown: the point taken at the origin's height
            known = np.isfinite(p[..., 2])
            ground = p.copy()
            ground[..., 2] = np.where(known, p[..., 2], 0.0)
            ecef = geodetic_to_ecef(*np.moveaxis(map_to_geodetic(ground, self.map_origin), -1, 0))
            enu = Site(geodetic=self.geodetic).local(ecef, Frame.ECEF)
            enu[..., 2] = np.where(known, enu[..., 2], np.nan)
            return enu
        if self._origin is None:
            raise ValueError("a fix in the local frame needs the site's local position")
        return p - self._origin

    def local_velocity(self, v: ArrayLike, frame: Frame, at: ArrayLike | None = None) -> Array:
        """A velocity (..., 3) in `frame` -> the site's ENU axes; a local velocity of a site on
        a map (`map_origin`) at its position `at` (..., 3), the map's axes turning from place to
        place: (local(at + v·τ) - local(at - v·τ))/2τ, τ = 1 s (its error v³τ²/R², µm/s)."""
        u = np.asarray(v, dtype=np.float64)
        if frame is not Frame.ECEF:
            if self.map_origin is None or self.geodetic is None:
                return u
            if at is None:
                raise ValueError("a local velocity on a geodetic map needs its position")
            here = np.asarray(at, dtype=np.float64)
            return (self.local(here + u, frame) - self.local(here - u, frame)) / 2.0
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
