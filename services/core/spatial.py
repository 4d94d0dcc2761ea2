"""α of eq. (1), ρ(d) = exp(-α·d), fitted from the references seen together (issue #15).

Every reference i of a scan gives ε₁ⁱ = δ₁ⁱ - δ̄₁ⁱ, eq. (6). The calibration error is common to
the references of a scan (the paper's offsets: δ̄₁ is the same for all), so it cancels in the
difference of two of them, which is the difference of their measurement errors alone:

    ε₁ⁱ - ε₁ʲ = vᵢ - vⱼ,    vᵢ = nᵢ - gᵢ   (radar noise minus the GPS error seen in the channel)
    var vᵢ = σᵢ² + σ_gᵢ²,   cov(vᵢ, vⱼ) = κ(ρ(dᵢⱼ))·σᵢ·σⱼ   (GPS errors independent)

κ is the correlation coefficient the correlation model reads from ρ (√ρ or ρ, `transfer`), dᵢⱼ
the distance between the two references' GPS positions. Per channel, the M - 1 contrasts
cⱼ = ε₁⁰ - ε₁ʲ of one scan are jointly Gaussian, N(0, L·Σ(α)·Lᵀ), with Σ(α) the M×M covariance
of v above and L = [1, -I]; their exact log-likelihood

    ℓ(α) = -½·(log det(L·Σ·Lᵀ) + cᵀ·(L·Σ·Lᵀ)⁻¹·c)

is summed over every scan on a fixed log-spaced grid of α, so the fit holds all it has seen in
(channels × grid) numbers. The estimate is the maximum of a parabola in log α through the best
grid point and its two neighbours; its standard deviation is from that parabola's curvature,
sd(log α) = 1/√(-ℓ''), sd(α) ≈ α·sd(log α). (All M - 1 contrasts are used, not the M(M-1)/2
pairs as if independent: pairs sharing a reference are correlated, and would overstate what the
data know.)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from errxfer.services.core.correction import RandomTransfer
from errxfer.services.core.transfer import CorrelationModel, correlation_coefficient, wrap_channels

Array = NDArray[np.float64]

GRID_MIN_PER_M = 1e-7  # ρ = 0.999 at 10 km
GRID_MAX_PER_M = 1e-1  # ρ = 0.37 at 10 m
GRID_PER_DECADE = 40
MIN_PAIRS = 10  # pairs before an estimate is given


@dataclass(frozen=True, slots=True)
class PairSamples:
    """One scan's references two by two, i < j, in `first`, `second` (P,) order.

    distance_m (*B, P) between their GPS positions; diff (*B, P, n) = ε₁ⁱ - ε₁ʲ (wrapped);
    var_i, var_j (*B, P, n) their var v; sigma_product (*B, P, n) = σᵢ·σⱼ, the plots' sigmas.
    """

    first: NDArray[np.intp]
    second: NDArray[np.intp]
    distance_m: Array
    diff: Array
    var_i: Array
    var_j: Array
    sigma_product: Array


def pair_samples(random: RandomTransfer) -> PairSamples | None:
    """Every pair i < j of the scan's M references (M on axis -2 of ε₁); None when M < 2."""
    eps1 = random.eps1
    m, n = eps1.shape[-2:]
    if m < 2:
        return None
    first, second = np.triu_indices(m, 1)
    gps = random.reference.gps_m[..., :n]
    sigma = random.reference.sigma
    return PairSamples(
        first=first,
        second=second,
        distance_m=np.linalg.norm(gps[..., first, :] - gps[..., second, :], axis=-1),
        diff=wrap_channels(eps1[..., first, :] - eps1[..., second, :]),
        var_i=random.var_v[..., first, :],
        var_j=random.var_v[..., second, :],
        sigma_product=sigma[..., first, :] * sigma[..., second, :],
    )


@dataclass(frozen=True, slots=True)
class AlphaFit:
    """The fit's state: log-likelihood (n, G) on the grid `alpha_grid_per_m` (G,), per channel,
    and the number of reference pairs summed into each channel (n,)."""

    model: CorrelationModel
    alpha_grid_per_m: Array
    loglik: Array
    pairs: NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class AlphaEstimate:
    """α per channel (n,) and its standard deviation, 1/m; NaN before `MIN_PAIRS` pairs, and sd
    inf where the maximum is at the grid's edge (the data bound α only from one side). `pairs`:
    the fewest pairs any channel has."""

    alpha_per_m: Array
    sd_per_m: Array
    pairs: int


def alpha_grid() -> Array:
    """The fixed log-spaced grid of α, GRID_PER_DECADE points a decade."""
    decades = np.log10(GRID_MAX_PER_M / GRID_MIN_PER_M)
    return np.logspace(
        np.log10(GRID_MIN_PER_M),
        np.log10(GRID_MAX_PER_M),
        round(decades * GRID_PER_DECADE) + 1,
    )


def alpha_fit_init(channels: int, model: CorrelationModel) -> AlphaFit:
    """Nothing seen yet, for a radar of `channels` channels."""
    if channels < 1:
        raise ValueError(f"channels must be >= 1, got {channels}")
    grid = alpha_grid()
    return AlphaFit(
        model=model,
        alpha_grid_per_m=grid,
        loglik=np.zeros((channels, grid.size)),
        pairs=np.zeros(channels, dtype=np.int64),
    )


def alpha_fit_update(fit: AlphaFit, samples: PairSamples | None) -> AlphaFit:
    """The fit with one scan's pairs added (every batch element a scan of its own); a scan or a
    channel whose numbers are not all finite is left out of that channel."""
    if samples is None:
        return fit
    n = fit.loglik.shape[0]
    if samples.diff.shape[-1] != n:
        raise ValueError(f"the fit has {n} channels, the samples {samples.diff.shape[-1]}")
    m = int(max(samples.first.max(), samples.second.max())) + 1
    if samples.first.size != m * (m - 1) // 2:
        raise ValueError(f"{samples.first.size} pairs are not every pair of {m} references")
    index = np.full((m, m), -1, dtype=np.intp)
    index[samples.first, samples.second] = np.arange(samples.first.size)
    index[samples.second, samples.first] = index[samples.first, samples.second]

    batch = samples.distance_m.shape[:-1]
    var = np.empty((*batch, m, n))  # var v per reference: 0 from pair (0, 1), j from (0, j)
    var[..., 0, :] = samples.var_i[..., index[0, 1], :]
    var[..., 1:, :] = samples.var_j[..., index[0, 1:], :]
    off = index >= 0
    dist = np.zeros((*batch, m, m))
    dist[..., off] = samples.distance_m[..., index[off]]
    prod = np.zeros((*batch, n, m, m))  # σᵢσⱼ off the diagonal
    prod[..., off] = np.moveaxis(samples.sigma_product, -1, -2)[..., index[off]]
    contrasts = samples.diff[..., index[0, 1:], :]  # (*B, M-1, n): ε₁⁰ - ε₁ʲ

    # Σ(α) per grid point, batch and channel: (G, *B, n, M, M); then L·Σ·Lᵀ (G, *B, n, M-1, M-1)
    grid = fit.alpha_grid_per_m
    rho = np.exp(-grid.reshape(-1, *([1] * (len(batch) + 2))) * dist[None])
    cov = correlation_coefficient(rho, fit.model)[..., None, :, :] * prod
    diag = np.arange(m)
    cov[..., diag, diag] = np.moveaxis(var, -1, -2)
    lcov = (
        cov[..., 0:1, 0:1] - cov[..., 0:1, 1:] - cov[..., 1:, 0:1] + cov[..., 1:, 1:]
    )  # L·Σ·Lᵀ with L = [1, -I]
    c = np.moveaxis(contrasts, -1, -2)[..., None]  # (*B, n, M-1, 1)
    finite = np.all(np.isfinite(c[..., 0]), axis=-1) & np.all(np.isfinite(lcov), axis=(0, -1, -2))
    c = np.where(finite[..., None, None], c, 0.0)
    lcov = np.where(finite[..., None, None], lcov, np.eye(m - 1))
    sign, logdet = np.linalg.slogdet(lcov)
    if np.any(sign <= 0):
        raise ValueError("the contrasts' covariance is not positive definite: check var v and σ")
    quad = (np.swapaxes(c, -1, -2) @ np.linalg.solve(lcov, c))[..., 0, 0]
    ll = np.where(finite, -0.5 * (logdet + quad), 0.0)  # (G, *B, n)
    ll = ll.reshape(grid.size, -1, n).sum(axis=1).T
    pairs = finite.reshape(-1, n).sum(axis=0) * samples.first.size
    return replace(fit, loglik=fit.loglik + ll, pairs=fit.pairs + pairs)


def alpha_estimate(fit: AlphaFit) -> AlphaEstimate:
    """The maximum of ℓ per channel, refined by a parabola in log α, with its sd (module doc)."""
    n, g = fit.loglik.shape
    log_grid = np.log(fit.alpha_grid_per_m)
    alpha = np.full(n, np.nan)
    sd = np.full(n, np.nan)
    for ch in range(n):
        if fit.pairs[ch] < MIN_PAIRS:
            continue
        ll = fit.loglik[ch]
        best = int(np.argmax(ll))
        if best in (0, g - 1):
            alpha[ch], sd[ch] = fit.alpha_grid_per_m[best], np.inf
            continue
        x = log_grid[best - 1 : best + 2]
        a2, a1, _ = np.polyfit(x - x[1], ll[best - 1 : best + 2], 2)
        if a2 >= 0:
            alpha[ch], sd[ch] = fit.alpha_grid_per_m[best], np.inf
            continue
        peak = x[1] - a1 / (2.0 * a2)
        alpha[ch] = np.exp(peak)
        sd[ch] = alpha[ch] / np.sqrt(-2.0 * a2)
    return AlphaEstimate(alpha_per_m=alpha, sd_per_m=sd, pairs=int(fit.pairs.min()))
