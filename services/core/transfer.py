"""Error separation, transfer and correction: eqs. (1) and (6)-(13), and the corrected covariance.

Arrays carry the two channels (range in m, bearing in rad) on a last axis of length 2; channel 1 is
an angle and is wrapped to (-π, π] wherever a difference is formed.

Error model, per channel, for the reference (1) and a corrected target (2) of one scan:

    δ₁ = b₁ + n₁ - g         reference error, eq. (4); g is the GPS error seen in the channel
    e₂ = C·b₁ + n₂           target 2's error: the transferred systematic part plus its own noise
    v  = n₁ - g              var v = σ₁² + σ_g²;  cov(n₂, v) = c₁₂ = κ·σ₁·σ₂

κ is the correlation coefficient of n₁ and n₂. The paper's ρ is read through a correlation model:
`variance_share` (n₂ = √ρ·n₁ + √(1-ρ)·w, the reading under which the paper's √ρ gain is optimal)
gives κ = √ρ; `coefficient` (ρ is the correlation coefficient) gives κ = ρ.

With a calibrator update δ̄₁ = (1 - a)·δ̄⁻ + a·δ₁ (δ̄⁻ of error u⁻, variance P⁻, see `calibration`),
eq. (6) gives ε₁ = (1 - a)·(v - u⁻), and eqs. (7), (11) and (13) leave target 2 with the error

    E = n₂ - T·v + (T - C)·u⁻,    T = C·a + G·(1 - a)           (T: the total gain on v)
    var E = σ₂² - 2·T·c₁₂ + T²·var v + (T - C)²·P⁻                 (`corrected_variance`)

The paper's gain is G = √ρ·C (eq. 11). The minimum-variance gain minimises var E over T:

    T* = (c₁₂ + C·P⁻) / (var v + P⁻),    G* = (T* - C·a) / (1 - a)

For a calibrator whose weights match its stated variances (cumulative mean, Kalman filter) this is
G* = c₁₂ / var v: with exact calibration and negligible GPS error, κ·σ₂/σ₁.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from errxfer.services.core.geometry import wrap_angle

Array = NDArray[np.float64]

RANGE, BEARING = 0, 1


class Gain(StrEnum):
    """How the random error ε₁ is mapped onto target 2."""

    PAPER = "paper"  # G = √R·C, eq. (11)
    MMSE = "mmse"  # the minimum-variance gain G* (module docstring)


class CorrelationModel(StrEnum):
    """What the paper's ρ means."""

    VARIANCE_SHARE = "variance_share"  # ρ is the share of variance in common: κ = √ρ
    COEFFICIENT = "coefficient"  # ρ is the correlation coefficient: κ = ρ


def wrap_channels(v: ArrayLike) -> Array:
    """Wrap the bearing channel (index 1 of the last axis) to (-π, π]; range is left as it is."""
    out = np.array(v, dtype=np.float64)
    out[..., BEARING] = wrap_angle(out[..., BEARING])
    return out


def correlation_from_distance(distance_m: ArrayLike, alpha_per_m: ArrayLike) -> Array:
    """Eq. (1): ρ = exp(-α·d), d the estimated distance between the targets (m), α in 1/m.

    `distance_m` (...,) and `alpha_per_m` per channel (2,) give ρ of shape (..., 2).
    """
    d = np.asarray(distance_m, dtype=np.float64)
    alpha = np.asarray(alpha_per_m, dtype=np.float64)
    if np.any(d < 0) or np.any(alpha < 0):
        raise ValueError(f"distance and alpha must be >= 0, got d={d}, alpha={alpha}")
    return np.exp(-alpha * d[..., None])


def correlation_coefficient(rho: ArrayLike, model: CorrelationModel) -> Array:
    """κ, the correlation coefficient of the two targets' random errors, from ρ under `model`."""
    r = np.asarray(rho, dtype=np.float64)
    if np.any((r < 0) | (r > 1)):
        raise ValueError(f"rho must be in [0, 1], got {r}")
    return np.sqrt(r) if model is CorrelationModel.VARIANCE_SHARE else r


def separate(delta: ArrayLike, systematic: ArrayLike) -> Array:
    """Eq. (6): ε₁(k) = δ₁(k) - δ̄₁(k)."""
    return wrap_channels(np.asarray(delta) - np.asarray(systematic))


def transfer_systematic(c: ArrayLike, systematic_ref: ArrayLike) -> Array:
    """Eqs. (7)-(9): δ̄₂(k) = C(k)·δ̄₁(k), C = diag(C_r, C_θ) per channel (≈ I in stable track)."""
    return np.asarray(c) * np.asarray(systematic_ref)


def transfer_random(gain: ArrayLike, random_ref: ArrayLike) -> Array:
    """Eq. (11) with the gain made explicit: ε₂(k) = G(k)·ε₁(k), G diagonal per channel."""
    return np.asarray(gain) * np.asarray(random_ref)


def correct(z: ArrayLike, systematic: ArrayLike, random: ArrayLike) -> Array:
    """Eq. (13): ẑ₂(k) = z₂(k) - δ̄₂(k) - ε₂(k)."""
    return wrap_channels(np.asarray(z) - np.asarray(systematic) - np.asarray(random))


def paper_gain(rho: ArrayLike, c: ArrayLike) -> Array:
    """Eq. (11)-(12): G = √R·C with R = diag(ρ_r, ρ_θ)."""
    return np.sqrt(np.asarray(rho, dtype=np.float64)) * np.asarray(c)


def optimal_total_gain(
    cross_cov: ArrayLike, var_v: ArrayLike, c: ArrayLike, prior_var: ArrayLike
) -> Array:
    """T* = (c₁₂ + C·P⁻) / (var v + P⁻), and T* = C when no earlier sample exists (P⁻ = inf)."""
    p = np.asarray(prior_var, dtype=np.float64)
    c_arr = np.broadcast_to(np.asarray(c, dtype=np.float64), p.shape)
    finite = np.isfinite(p)
    p0 = np.where(finite, p, 0.0)
    t = (np.asarray(cross_cov) + c_arr * p0) / (np.asarray(var_v) + p0)
    return np.where(finite, t, c_arr)


def mmse_gain(
    cross_cov: ArrayLike, var_v: ArrayLike, c: ArrayLike, prior_var: ArrayLike, weight: ArrayLike
) -> Array:
    """G* = (T* - C·a) / (1 - a), the gain on ε₁ giving the total gain T*; 0 where a = 1."""
    a = np.asarray(weight, dtype=np.float64)
    t = optimal_total_gain(cross_cov, var_v, c, prior_var)
    one_minus_a = 1.0 - a
    out = np.zeros(np.broadcast(t, a).shape)
    np.divide(t - np.asarray(c) * a, one_minus_a, out=out, where=one_minus_a > 0)
    return out


def total_gain(gain: ArrayLike, c: ArrayLike, weight: ArrayLike) -> Array:
    """T = C·a + G·(1 - a): the weight of this scan's v = n₁ - g in what is subtracted from z₂."""
    a = np.asarray(weight, dtype=np.float64)
    return np.asarray(c) * a + np.asarray(gain) * (1.0 - a)


def corrected_variance(
    var_target: ArrayLike,
    cross_cov: ArrayLike,
    var_v: ArrayLike,
    total: ArrayLike,
    c: ArrayLike,
    prior_var: ArrayLike,
) -> Array:
    """var E = σ₂² - 2·T·c₁₂ + T²·var v + (T - C)²·P⁻, per channel (m², rad²).

    The last term vanishes where T = C (including P⁻ = inf, the first sample).
    """
    t = np.asarray(total, dtype=np.float64)
    lag = t - np.asarray(c)
    p = np.asarray(prior_var, dtype=np.float64)
    calib = np.zeros(np.broadcast(lag, p).shape)
    np.multiply(lag**2, p, out=calib, where=lag != 0)
    return (
        np.asarray(var_target) - 2.0 * t * np.asarray(cross_cov) + t**2 * np.asarray(var_v) + calib
    )
