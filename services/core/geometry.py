"""Radar geometry: polar <-> Cartesian, angle wrapping, eq. (2), covariances.

Convention (the paper's Fig. 1): a 2-D plot is (r, θ) in the radar's local frame, centred on the
radar site, with x = r·cos θ and y = r·sin θ; θ is measured counter-clockwise from the x axis
(east), in radians, and lies in (-π, π]. A 3-D plot adds the elevation φ above the horizontal
plane, r is then the slant range: x = r·cos φ·cos θ, y = r·cos φ·sin θ, z = r·sin φ. Every
function broadcasts over leading array dimensions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

TWO_PI = 2.0 * np.pi


def wrap_angle(angle_rad: ArrayLike) -> Array:
    """Wrap an angle or an angle difference to (-π, π].

    a - 2π·ceil((a - π) / 2π): π stays π, and -π maps to π.
    """
    a = np.asarray(angle_rad, dtype=np.float64)
    return a - TWO_PI * np.ceil((a - np.pi) / TWO_PI)


def polar_to_cartesian(
    range_m: ArrayLike, bearing_rad: ArrayLike, elevation_rad: ArrayLike | None = None
) -> Array:
    """(r, θ) -> (x, y) = (r·cos θ, r·sin θ), or with φ, (r·cos φ·cos θ, r·cos φ·sin θ,
    r·sin φ); stacked on a last axis of length 2 or 3."""
    r = np.asarray(range_m, dtype=np.float64)
    theta = np.asarray(bearing_rad, dtype=np.float64)
    if elevation_rad is None:
        out = np.empty((*np.broadcast_shapes(r.shape, theta.shape), 2))
        np.multiply(r, np.cos(theta), out=out[..., 0])
        np.multiply(r, np.sin(theta), out=out[..., 1])
        return out
    phi = np.asarray(elevation_rad, dtype=np.float64)
    h = r * np.cos(phi)
    out = np.empty((*np.broadcast_shapes(h.shape, theta.shape), 3))
    np.multiply(h, np.cos(theta), out=out[..., 0])
    np.multiply(h, np.sin(theta), out=out[..., 1])
    np.multiply(r, np.sin(phi), out=out[..., 2])
    return out


def cartesian_to_polar(xy_m: ArrayLike) -> Array:
    """(x, y) on a last axis of length 2 -> (r, θ) = (√(x² + y²), atan2(y, x)); (x, y, z) ->
    (slant range, θ, φ = atan2(z, √(x² + y²))).

    The paper's eq. (4) writes θ = arcsin(y / r), which is only right for x >= 0; atan2 is right in
    all four quadrants.
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    x, y = xy[..., 0], xy[..., 1]
    out = np.empty(xy.shape)
    ground = np.hypot(x, y)
    out[..., 1] = np.arctan2(y, x)
    if xy.shape[-1] == 2:
        out[..., 0] = ground
        return out
    z = xy[..., 2]
    out[..., 0] = np.hypot(ground, z)
    out[..., 2] = np.arctan2(z, ground)
    return out


def plot_to_cartesian(z: ArrayLike) -> Array:
    """Plots (..., n), n = 2 (r, θ) or 3 (r, θ, φ) -> (..., n) Cartesian."""
    p = np.asarray(z, dtype=np.float64)
    return polar_to_cartesian(p[..., 0], p[..., 1], p[..., 2] if p.shape[-1] == 3 else None)


def per_channel(values: ArrayLike, n: int) -> Array:
    """A configured [range, bearing] pair for n channels: in 3-D the elevation, an angle too,
    takes the bearing's value."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape[-1] == n:
        return v
    if v.shape[-1] == 2 and n == 3:
        return np.concatenate([v, v[..., 1:2]], axis=-1)
    raise ValueError(f"{v.shape[-1]} values for {n} channels")


def cartesian_error(
    range_m: ArrayLike,
    bearing_rad: ArrayLike,
    range_error_m: ArrayLike,
    bearing_error_rad: ArrayLike,
) -> Array:
    """Eq. (2): the exact Cartesian error (x̃, ỹ) caused by polar errors (r̃, θ̃) at (r, θ).

        x̃ = (r + r̃)·cos(θ + θ̃) - r·cos θ,    ỹ = (r + r̃)·sin(θ + θ̃) - r·sin θ

    which is the paper's expanded form, r·cos θ (cos θ̃ - 1) - r̃ sin θ sin θ̃ - r sin θ sin θ̃ +
    r̃ cos θ cos θ̃ for x̃ and likewise for ỹ, with no small-error approximation.
    """
    r = np.asarray(range_m, dtype=np.float64)
    theta = np.asarray(bearing_rad, dtype=np.float64)
    dr = np.asarray(range_error_m, dtype=np.float64)
    dtheta = np.asarray(bearing_error_rad, dtype=np.float64)
    return polar_to_cartesian(r + dr, theta + dtheta) - polar_to_cartesian(r, theta)


def polar_jacobian(range_m: ArrayLike, bearing_rad: ArrayLike) -> Array:
    """J = ∂(x, y)/∂(r, θ) = [[cos θ, -r sin θ], [sin θ, r cos θ]], shape (..., 2, 2)."""
    r = np.asarray(range_m, dtype=np.float64)
    theta = np.asarray(bearing_rad, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -r * s], axis=-1), np.stack([s, r * c], axis=-1)], axis=-2)


def polar_to_cartesian_covariance(
    range_m: ArrayLike, bearing_rad: ArrayLike, covariance_polar: ArrayLike
) -> Array:
    """Linearised conversion of a (r, θ) covariance to (x, y): P_xy = J·P_rθ·Jᵀ.

    `covariance_polar` is (..., 2, 2) in [[m², m·rad], [m·rad, rad²]]. The linearisation error is
    of order r·σ_θ²: at the paper's 36 km and 1 mrad, 0.04 m beside a 36 m cross-range sigma.
    """
    j = polar_jacobian(range_m, bearing_rad)
    p = np.asarray(covariance_polar, dtype=np.float64)
    return j @ p @ np.swapaxes(j, -1, -2)


def ground_position(
    range_m: float,
    bearing_rad: float,
    elevation_rad: float | None,
    covariance: ArrayLike,
    height_m: float = 0.0,
    sigma_height_m: float = 0.0,
    slant: bool = True,
) -> tuple[Array, Array]:
    """A plot's horizontal position (x, y) in its radar's frame and its linearised covariance:
    the one plot -> map projection (the tracker's and the viewer's).

    - 3-D, (r, θ, φ) with a 3x3 covariance: x = r·cos φ·cos θ, y = r·cos φ·sin θ, P = J·P·Jᵀ.
    - 2-D with a ground range (`slant` False), (r, θ) with a 2x2 covariance: x = r·cos θ.
    - 2-D with a slant range (a real 2-D radar's): the ground range is d = √(r² - Δh²), with
      Δh = `height_m` the target's height above the antenna (its Mode C altitude, or a default,
      minus the site's height), known to `sigma_height_m`. Then ∂d/∂r = r/d, ∂d/∂h = -Δh/d, and

          var d = (r/d)²·σ_r² + (Δh/d)²·σ_h² + σ_h⁴/(2d²),   cov(d, θ) = (r/d)·σ_rθ,

      the last term the second order of d in h (Var[a·e + b·e²] = a²σ² + 2b²σ⁴ for e ~ N(0, σ²),
      b = -1/(2d)): it is what remains when Δh = 0 and the height is unknown. (d, θ) then map to
      (x, y) as a ground-range plot. A slant range shorter than |Δh| raises ValueError.
    """
    p = np.asarray(covariance, dtype=np.float64)
    if elevation_rad is not None:
        r, c, s = range_m, np.cos(bearing_rad), np.sin(bearing_rad)
        ce, se = np.cos(elevation_rad), np.sin(elevation_rad)
        j = np.array([[ce * c, -r * ce * s, -r * se * c], [ce * s, r * ce * c, -r * se * s]])
        xy = polar_to_cartesian(range_m, bearing_rad, elevation_rad)[:2]
        return xy, j @ p @ j.T
    ground, p_ground = range_m, p
    if slant and (height_m != 0.0 or sigma_height_m != 0.0):
        if range_m <= abs(height_m):
            raise ValueError(f"slant range {range_m} m is not longer than the height {height_m} m")
        ground = float(np.sqrt((range_m - height_m) * (range_m + height_m)))
        k, s2 = range_m / ground, sigma_height_m**2
        var = k * k * p[0, 0] + (height_m / ground) ** 2 * s2 + s2 * s2 / (2.0 * ground**2)
        p_ground = np.array([[var, k * p[0, 1]], [k * p[1, 0], p[1, 1]]])
    return (
        polar_to_cartesian(ground, bearing_rad),
        polar_to_cartesian_covariance(ground, bearing_rad, p_ground),
    )


def diagonal_covariance(variance: ArrayLike) -> Array:
    """Per-channel variances (..., n) -> diagonal covariance matrices (..., n, n)."""
    v = np.asarray(variance, dtype=np.float64)
    return v[..., :, None] * np.eye(v.shape[-1])
