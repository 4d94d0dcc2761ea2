"""The reference target's measurement error, eq. (4), and its variance."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from errxfer.services.core.geometry import wrap_angle

Array = NDArray[np.float64]


class Reference(NamedTuple):
    """The reference target in one scan: its radar plot and its GPS fix, time- and space-registered.

    z: (..., n) plot (range m, bearing rad[, elevation rad]), n = 2 or 3; sigma: (..., n) the
    plot's stated sigmas; gps_m: (..., m) GPS position in the radar's frame (x, y[, z], site
    subtracted), at the plot's time, m = n, or m = 3 for a 2-D radar whose range is the slant
    range (its height then makes the slant excess); gps_sigma_m: (...) GPS sigma per horizontal
    axis; gps_sigma_z_m: (...) vertical (default: the horizontal); rate: (..., n) the
    reference's polar rates from its GPS velocity, or None (needed only for a time offset).

    The references of one scan, as `correction.calibrate` takes them, carry a reference axis M
    just before the channel axis: z, sigma (*B, M, n), gps_m (*B, M, m), gps_sigma_m (*B, M)
    (`stack_references`).
    """

    z: Array
    sigma: Array
    gps_m: Array
    gps_sigma_m: Array
    rate: Array | None = None
    gps_sigma_z_m: Array | None = None


def stack_references(refs: Sequence[Reference]) -> Reference:
    """One-reference References (arrays (*B, n), gps_sigma_m (*B)) stacked on a new reference
    axis M just before the channel axis; a missing rate is 0 and a missing vertical GPS sigma
    the horizontal one, where any of them has one (else both stay None)."""
    if not refs:
        raise ValueError("no reference to stack")
    rate = None
    if any(r.rate is not None for r in refs):
        rate = _stack([np.zeros_like(r.z) if r.rate is None else r.rate for r in refs], -2)
    sigma_z = None
    if any(r.gps_sigma_z_m is not None for r in refs):
        sigma_z = _stack(
            [r.gps_sigma_m if r.gps_sigma_z_m is None else r.gps_sigma_z_m for r in refs], -1
        )
    return Reference(
        z=_stack([r.z for r in refs], -2),
        sigma=_stack([r.sigma for r in refs], -2),
        gps_m=_stack([r.gps_m for r in refs], -2),
        gps_sigma_m=_stack([r.gps_sigma_m for r in refs], -1),
        rate=rate,
        gps_sigma_z_m=sigma_z,
    )


def _stack(arrays: list[Array], axis: int) -> Array:
    """`np.stack(arrays, axis)`: of one array, a view of it with that axis (length 1) added, no
    copy; with the new axis first (unbatched references), the same array made by one `np.array`
    call (np.stack costs several times more on a few numbers)."""
    if len(arrays) == 1:
        a = np.asarray(arrays[0])
        return a[(..., None) + (slice(None),) * (-axis - 1)]
    if np.ndim(arrays[0]) + 1 + axis == 0:
        return np.array(arrays, dtype=np.float64)
    return np.stack([np.asarray(a) for a in arrays], axis=axis)


def select(ref: Reference, index: int | list[int]) -> Reference:
    """The references `index` of stacked ones (`stack_references`), on the reference axis M: a
    list keeps the axis (those rows, in that order), an int removes it (that one reference)."""
    return Reference(
        z=ref.z[..., index, :],
        sigma=ref.sigma[..., index, :],
        gps_m=ref.gps_m[..., index, :],
        gps_sigma_m=ref.gps_sigma_m[..., index],
        rate=None if ref.rate is None else ref.rate[..., index, :],
        gps_sigma_z_m=None if ref.gps_sigma_z_m is None else ref.gps_sigma_z_m[..., index],
    )


def polar_rate(p_m: Array, v_mps: Array) -> Array:
    """Polar rates of a point at p moving at v: ṙ = p·v/r, θ̇ = (x·vy - y·vx)/d² (d the ground
    range), and in 3-D φ̇ = (d·vz - z·ḋ)/r² with ḋ = (x·vx + y·vy)/d."""
    x, y = p_m[..., 0], p_m[..., 1]
    vx, vy = v_mps[..., 0], v_mps[..., 1]
    ground2 = x * x + y * y
    bearing = (x * vy - y * vx) / ground2
    if p_m.shape[-1] == 2:
        return np.stack([(x * vx + y * vy) / np.sqrt(ground2), bearing], axis=-1)
    z, vz = p_m[..., 2], v_mps[..., 2]
    ground = np.sqrt(ground2)
    r2 = ground2 + z * z
    ground_dot = (x * vx + y * vy) / ground
    range_dot = (x * vx + y * vy + z * vz) / np.sqrt(r2)
    return np.stack([range_dot, bearing, (ground * vz - z * ground_dot) / r2], axis=-1)


def reference_error(ref: Reference) -> tuple[Array, Array]:
    """Eq. (4) with atan2: δ_r1 = r₁ - |p₁|, δ_θ1 = wrap(θ₁ - atan2(y₁, x₁)), and in 3-D
    δ_φ1 = φ₁ - atan2(z₁, d₁) (d the ground range). A 2-D radar given a 3-D GPS position
    measures slant range: δ_r1 = r₁ - √(x₁² + y₁² + z₁²), and its bearing as above.

    (r = √(d² + z²) and θ, φ by atan2 in every quadrant: the paper's θ = arcsin(y / r) is only
    right for x >= 0; `geometry.cartesian_to_polar`.)

    Returns δ₁ (..., n) and var v (..., n): the plot's variance plus the GPS error seen in each
    channel. With a 2-D position an isotropic σ_g gives σ_g² in range and σ_g²/r² in bearing;
    with a 3-D one, with vertical σ_z, σ_g²·cos²φ + σ_z²·sin²φ in range, σ_g²/d² in bearing and
    (σ_g²·sin²φ + σ_z²·cos²φ)/r² in elevation, where cos²φ = d²/r² and sin²φ = z²/r².
    """
    p = np.asarray(ref.gps_m, dtype=np.float64)
    x, y = p[..., 0], p[..., 1]
    d2 = x * x + y * y
    three = p.shape[-1] == 3
    z2 = p[..., 2] * p[..., 2] if three else 0.0
    r2 = d2 + z2 if three else d2
    r = np.sqrt(r2)
    if r.size and np.fmin.reduce(r, axis=None) <= 0:
        raise ValueError(f"GPS position at the radar site: {ref.gps_m}")
    plot = np.asarray(ref.z, dtype=np.float64)
    n = plot.shape[-1]
    shape = (*r.shape, n)
    delta = np.empty(shape if plot.shape == shape else np.broadcast_shapes(plot.shape, shape))
    np.subtract(plot[..., 0], r, out=delta[..., 0])
    delta[..., 1] = wrap_angle(plot[..., 1] - np.arctan2(y, x))
    if n == 3:
        np.subtract(plot[..., 2], np.arctan2(p[..., 2], np.sqrt(d2)), out=delta[..., 2])
    var = np.empty(delta.shape)
    np.square(ref.sigma, out=var)
    # each channel's view added to in place (`var[..., k] += x` would also write it back)
    var_r, var_b = var[..., 0], var[..., 1]
    g2 = np.square(ref.gps_sigma_m)
    var_b += g2 / d2
    if not three:
        var_r += g2
        return delta, var
    s2 = g2 if ref.gps_sigma_z_m is None else np.square(ref.gps_sigma_z_m)
    var_r += (g2 * d2 + s2 * z2) / r2
    if n == 3:
        var_e = var[..., 2]
        var_e += (g2 * z2 + s2 * d2) / (r2 * r2)
    return delta, var
