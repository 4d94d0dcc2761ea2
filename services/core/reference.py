"""The reference target's measurement error, eq. (4), and its variance."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.core.geometry import cartesian_to_polar
from services.core.transfer import wrap_channels

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Reference:
    """The reference target in one scan: its radar plot and its GPS fix, time- and space-registered.

    z: (..., 2) plot (range m, bearing rad); sigma: (..., 2) the plot's stated sigmas;
    gps_xy_m: (..., 2) GPS position in the radar's frame (site subtracted), at the plot's time;
    gps_sigma_m: (...) GPS sigma per axis (isotropic in x and y);
    rate: (..., 2) the reference's polar rates (ṙ, θ̇) from its GPS velocity, or None (needed
    only to estimate a time offset).
    """

    z: Array
    sigma: Array
    gps_xy_m: Array
    gps_sigma_m: Array
    rate: Array | None = None


def polar_rate(xy_m: Array, v_mps: Array) -> Array:
    """(ṙ, θ̇) of a point at (x, y) moving at (vx, vy): ṙ = (x·vx + y·vy)/r,
    θ̇ = (x·vy - y·vx)/r²."""
    x, y = xy_m[..., 0], xy_m[..., 1]
    vx, vy = v_mps[..., 0], v_mps[..., 1]
    r2 = x * x + y * y
    return np.stack([(x * vx + y * vy) / np.sqrt(r2), (x * vy - y * vx) / r2], axis=-1)


def reference_error(ref: Reference) -> tuple[Array, Array]:
    """Eq. (4) with atan2: δ_r1 = r₁ - √(x₁² + y₁²), δ_θ1 = wrap(θ₁ - atan2(y₁, x₁)).

    Returns δ₁ (..., 2) and var v (..., 2): the plot's variance plus the GPS error seen in each
    channel, σ_g² in range and σ_g²/r² in bearing (an isotropic GPS error projects to independent
    radial and tangential parts).
    """
    polar = cartesian_to_polar(ref.gps_xy_m)
    if np.any(polar[..., 0] <= 0):
        raise ValueError(f"GPS position at the radar site: {ref.gps_xy_m}")
    delta = wrap_channels(ref.z - polar)
    g2 = np.square(np.asarray(ref.gps_sigma_m, dtype=np.float64))
    gps_var = np.stack([g2 * np.ones_like(polar[..., 0]), g2 / polar[..., 0] ** 2], axis=-1)
    return delta, np.square(ref.sigma) + gps_var
