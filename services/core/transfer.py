"""Error separation, transfer and correction: eqs. (1) and (6)-(13), and the corrected covariance.

Arrays carry the two channels (range in m, bearing in rad) on a last axis of length 2; channel 1 is
an angle and is wrapped to (-π, π] wherever a difference is formed.

Error model, per channel, for M references i (1) and a corrected target (2) of one scan:

    δᵢ = b + nᵢ - gᵢ          reference i's error, eq. (4); gᵢ its GPS error seen in the channel
    e₂ = C·b + n₂             target 2's error: the transferred systematic part plus its own noise
    vᵢ = nᵢ - gᵢ              Σ_v,ii = var vᵢ = σᵢ² + σ_gᵢ²,  Σ_v,ij = κᵢⱼ·σᵢ·σⱼ  (i ≠ j)
                              cᵢ = cov(n₂, vᵢ) = κ₂ᵢ·σ₂·σᵢ     (GPS errors independent)

κ is the correlation coefficient of two targets' radar noises. The paper's ρ (fixed, or eq. (1)
ρ = exp(-α·d) with d between the two) is read through a correlation model: `variance_share`
(n₂ = √ρ·n₁ + √(1-ρ)·w, the reading under which the paper's √ρ gain is optimal) gives κ = √ρ;
`coefficient` (ρ is the correlation coefficient) gives κ = ρ.

The calibrator takes the scan's M samples as one (see `calibration.Calibrator.update_many`):
δ̄ = (1 - a)·δ̄⁻ + Σ aᵢ·δᵢ, a = Σ aᵢ, δ̄⁻ of error u⁻ and variance P⁻. So δ̄ - b = (1 - a)·u⁻ +
Σ aᵢ·vᵢ, eq. (6) gives ε₁ⁱ = δᵢ - δ̄ = vᵢ - (1 - a)·u⁻ - Σⱼ aⱼ·vⱼ, and eqs. (7), (11) and (13),
ẑ₂ = z₂ - C·δ̄ - Σ Gᵢ·ε₁ⁱ, leave target 2 with the error

    E = n₂ - Σ Tᵢ·vᵢ - L·u⁻,   Tᵢ = Gᵢ + (C - ΣG)·aᵢ,   L = (C - ΣG)·(1 - a)   (`total_gain`)
    Σ Tᵢ + L = C                                          (unbiased: b cancels whatever G)
    var E = σ₂² - 2·Tᵀc + Tᵀ·Σ_v·T + L²·P⁻                (`corrected_variance`)

The paper's gain is G = √ρ·C (eq. 11) on the nearest reference alone. The minimum-variance gains
(simple / co-kriging: the best linear unbiased predictor of n₂ from the vᵢ, the calibration error
included) minimise var E over T under the constraint, a Lagrange solve (`optimal_total_gain`):

    (Σ_v + P⁻·11ᵀ)·T* = c + C·P⁻·1;   P⁻ = inf: L = 0, [Σ_v 1; 1ᵀ 0]·[T*; λ] = [c; C]

and G* from T* and the aᵢ (`mmse_gain`). With one reference this is T* = (c₁₂ + C·P⁻)/(var v + P⁻),
G* = (T* - C·a)/(1 - a); for a calibrator whose weights match its stated variances (cumulative
mean, Kalman filter), G* = c₁₂/var v: with exact calibration and negligible GPS error, κ·σ₂/σ₁.
Arrays of the gain functions carry the reference axis M last, and a leading shape per channel.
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
    return _wrapped(np.array(v, dtype=np.float64))


def sum_last(x: Array) -> Array:
    """Σ over the last axis (the reference axis M of the gain functions' arrays): of one term,
    that term itself (a view; the same number a reduction gives, without its cost, several
    times a ufunc's, on the few numbers of one scan)."""
    return x[..., 0] if x.shape[-1] == 1 else np.add.reduce(x, axis=-1)


def _wrapped(out: Array) -> Array:
    """`out` (a new array) with its bearing channel wrapped (`wrap_channels`), in it."""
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
    return _wrapped(np.subtract(delta, systematic, dtype=np.float64))


def transfer_systematic(c: ArrayLike, systematic_ref: ArrayLike) -> Array:
    """Eqs. (7)-(9): δ̄₂(k) = C(k)·δ̄₁(k), C = diag(C_r, C_θ) per channel (≈ I in stable track)."""
    return np.asarray(c) * np.asarray(systematic_ref)


def transfer_random(gain: ArrayLike, random_ref: ArrayLike) -> Array:
    """Eq. (11) with the gains made explicit, over M references: ε₂(k) = Σᵢ Gᵢ(k)·ε₁ⁱ(k), per
    channel; `gain` and `random_ref` carry the reference axis M last (one reference: G·ε₁)."""
    return np.asarray(sum_last(np.asarray(gain) * np.asarray(random_ref)))


def correct(z: ArrayLike, systematic: ArrayLike, random: ArrayLike) -> Array:
    """Eq. (13): ẑ₂(k) = z₂(k) - δ̄₂(k) - ε₂(k)."""
    return _wrapped(np.subtract(np.subtract(z, systematic, dtype=np.float64), random))


def paper_gain(rho: ArrayLike, c: ArrayLike) -> Array:
    """Eq. (11)-(12): G = √R·C with R = diag(ρ_r, ρ_θ)."""
    return np.sqrt(np.asarray(rho, dtype=np.float64)) * np.asarray(c)


def prior_share(weight: ArrayLike) -> Array:
    """1 - a, a = Σ aᵢ over the last axis: the prior's share in δ̄; 0 where a is 1 to rounding
    (1e-12: the GLS weights of a first sample sum to 1 only so), no earlier sample in δ̄."""
    rest = 1.0 - sum_last(np.asarray(weight, dtype=np.float64))
    return np.where(rest > 1e-12, rest, 0.0)


def optimal_total_gain(
    cov_v: ArrayLike,
    cross_cov: ArrayLike,
    c: ArrayLike,
    prior_var: ArrayLike,
    weight: ArrayLike,
    exclude: ArrayLike | None = None,
) -> Array:
    """T* (..., M), the total gains minimising var E subject to Σ Tᵢ + L = C (module docstring).

    Per channel: `cov_v` Σ_v (..., M, M), `cross_cov` c (..., M), `c` C (...), `prior_var` P⁻
    (...) and `weight` the aᵢ (..., M). The Lagrange conditions are the (M + 2) system

        [ Σ_v     1    k ] [ T  ]   [ c     ]
        [ P⁻·1ᵀ  -1    0 ] [ λ  ] = [ P⁻·C  ]      (λ = P⁻·(1ᵀT - C), i.e. L = -λ/P⁻)
        [ kᵀ      0    0 ] [ μ  ]   [ aᵢ·C  ]

    The second row (1ᵀT - λ/P⁻ = C, scaled by P⁻ so that P⁻ = 0, a prior without error, gives
    λ = 0 and no division) leaves L free at the cost L²·P⁻, or is 1ᵀT = C, holding L = 0, where
    P⁻ = inf or a = Σ aᵢ = 1 (no earlier sample in δ̄: L = (C - ΣG)·(1 - a) = 0 whatever G).
    The third row, only where `exclude` (one-hot (..., M)) names a reference i and a < 1, is
    Gᵢ = 0 (the target is reference i, corrected from the others): Tᵢ = (C - ΣG)·aᵢ and
    L = (C - ΣG)·(1 - a), so (1 - a)·Tᵢ - aᵢ·L = 0, k = (1 - a)·eᵢ + aᵢ·1 (at a = 1 every T with
    ΣT = C has a G with Gᵢ = 0, and the row is left out). Σ_v and c are scaled by Σ_v's mean
    variance first, which leaves T as it is and the system well conditioned in any unit (m²,
    rad²). The matrix depends on the scan (Σ_v, P⁻, the aᵢ; and the target where `exclude` names
    one), the right-hand side on each plot (c): `solve_shared` factors each matrix once for all
    the plots that share it.

    One reference: (var v + P⁻)·T = c₁₂ + C·P⁻, today's T* = (c₁₂ + C·P⁻)/(var v + P⁻), and T* = C
    when P⁻ = inf."""
    sv, cr = np.asarray(cov_v, dtype=np.float64), np.asarray(cross_cov, dtype=np.float64)
    w = np.asarray(weight, dtype=np.float64)
    m = cr.shape[-1]
    shapes = [sv.shape[:-2], np.shape(c), np.shape(prior_var), w.shape[:-1]]
    if exclude is not None:
        shapes.append(np.shape(exclude)[:-1])
    lead = np.broadcast_shapes(*shapes)  # the matrix's
    scale = np.broadcast_to(np.trace(sv, axis1=-2, axis2=-1) / m, lead)
    p = np.broadcast_to(np.asarray(prior_var, dtype=np.float64), lead)
    rest = np.broadcast_to(prior_share(w), lead)
    cc = np.broadcast_to(np.asarray(c, dtype=np.float64), lead)
    free_lag = np.isfinite(p) & (rest > 0)
    kkt = np.zeros((*lead, m + 2, m + 2))
    kkt[..., :m, :m] = sv / scale[..., None, None]
    row = np.ones(lead)  # the second row's factor: P⁻ (scaled) where L is free
    np.divide(p, scale, out=row, where=free_lag)
    kkt[..., :m, m] = 1.0
    kkt[..., m, :m] = row[..., None]
    kkt[..., m, m] = np.where(free_lag, -1.0, 0.0)
    scaled = cr / scale[..., None]  # the plots' own: their cross-covariances, not the matrix
    rhs = np.zeros((*scaled.shape[:-1], m + 2))
    rhs[..., :m] = scaled
    rhs[..., m] = row * cc
    if exclude is None:
        kkt[..., m + 1, m + 1] = 1.0
    else:
        e = np.broadcast_to(np.asarray(exclude, dtype=np.float64), (*lead, m))
        own = np.sum(e * w, axis=-1)
        active = (e.sum(axis=-1) > 0) & (rest > 0)
        k = np.where(active[..., None], rest[..., None] * e + own[..., None], 0.0)
        kkt[..., :m, m + 1] = kkt[..., m + 1, :m] = k
        kkt[..., m + 1, m + 1] = np.where(active, 0.0, 1.0)
        rhs[..., m + 1] = np.where(active, own * cc, 0.0)
    return solve_shared(kkt, rhs)[..., :m]


def solve_shared(a: Array, b: Array) -> Array:
    """x (..., K) with a·x = b, for matrices a (..., K, K) that broadcast against b (..., K),
    each distinct matrix factored once: the leading axes where a has length 1 and b does not (a
    scan's plots, sharing their scan's matrix) become columns of one K x P right-hand side.
    The numbers are those of one solve per right-hand side (LU with partial pivoting)."""
    nd, k = max(a.ndim - 2, b.ndim - 1), b.shape[-1]
    a_lead, b_lead = (
        (1,) * (nd + 2 - a.ndim) + a.shape[:-2],
        (1,) * (nd + 1 - b.ndim) + b.shape[:-1],
    )
    shared = [i for i in range(nd) if a_lead[i] == 1 and b_lead[i] > 1]
    if not shared:
        return np.asarray(np.linalg.solve(a, b[..., None])[..., 0])
    kept = [i for i in range(nd) if i not in shared]
    order = (*kept, nd, *shared)
    cols = np.transpose(b.reshape((*b_lead, k)), order)  # (kept..., K, shared...)
    kept_shape = tuple(max(a_lead[i], b_lead[i]) for i in kept)
    cols = np.broadcast_to(cols, (*kept_shape, *cols.shape[len(kept) :]))
    mat = a.reshape((*(a_lead[i] for i in kept), k, k))
    x = np.linalg.solve(mat, cols.reshape((*kept_shape, k, -1))).reshape(cols.shape)
    return np.asarray(np.transpose(x, np.argsort(order)))


def mmse_gain(
    cov_v: ArrayLike,
    cross_cov: ArrayLike,
    c: ArrayLike,
    prior_var: ArrayLike,
    weight: ArrayLike,
    exclude: ArrayLike | None = None,
) -> Array:
    """G* (..., M), the gains on the ε₁ⁱ that give the total gains T* (`optimal_total_gain`).

    From Tᵢ = Gᵢ + (C - S)·aᵢ with S = ΣG: ΣT = S·(1 - a) + C·a, so S = (ΣT - C·a)/(1 - a) and
    Gᵢ = Tᵢ - (C - S)·aᵢ. At a = 1 the G giving T are a line (G + t·a gives the same T): take
    S = 0, or with `exclude` naming i the one with Gᵢ = 0, S = C - Tᵢ/aᵢ. The excluded Gᵢ is set
    to exactly 0. One reference: G* = (T* - C·a)/(1 - a), and 0 where a = 1."""
    t = optimal_total_gain(cov_v, cross_cov, c, prior_var, weight, exclude)
    w = np.asarray(weight, dtype=np.float64)
    a = w.sum(axis=-1)
    cc = np.asarray(c, dtype=np.float64)
    one_minus_a = prior_share(w)
    s = np.zeros(np.broadcast_shapes(t.shape[:-1], a.shape, cc.shape))
    np.divide(t.sum(axis=-1) - cc * a, one_minus_a, out=s, where=one_minus_a > 0)
    if exclude is not None:
        e = np.asarray(exclude, dtype=bool)
        own_t, own_a = np.sum(t * e, axis=-1), np.sum(w * e, axis=-1)
        pick = (one_minus_a <= 0) & (own_a != 0)
        s = np.where(pick, cc - own_t / np.where(pick, own_a, 1.0), s)
    g = t - (cc - s)[..., None] * w
    return g if exclude is None else np.where(np.asarray(exclude, dtype=bool), 0.0, g)


def total_gain(gain: ArrayLike, c: ArrayLike, weight: ArrayLike) -> tuple[Array, Array]:
    """T (..., M) and L (...) of gains G (..., M): Tᵢ = Gᵢ + (C - ΣG)·aᵢ, the weight of this
    scan's vᵢ in what is subtracted from z₂, and L = (C - ΣG)·(1 - a), that of the prior's error
    u⁻; Σ Tᵢ + L = C. One reference: T = C·a + G·(1 - a), L = C - T."""
    g, w = np.asarray(gain, dtype=np.float64), np.asarray(weight, dtype=np.float64)
    rest = np.asarray(c) - sum_last(g)
    return g + rest[..., None] * w, rest * prior_share(w)


def corrected_variance(
    var_target: ArrayLike | None,
    cross_cov: ArrayLike | None,
    cov_v: ArrayLike,
    total: ArrayLike,
    lag: ArrayLike,
    prior_var: ArrayLike,
) -> Array:
    """var E = σ₂² - 2·Tᵀc + Tᵀ·Σ_v·T + L²·P⁻, per channel (m², rad²): `cross_cov` c and `total`
    T (..., M), `cov_v` Σ_v (..., M, M), `lag` L and `prior_var` P⁻ (...).

    The last term vanishes where L = 0 (including P⁻ = inf, the first sample). One reference:
    σ₂² - 2·T·c₁₂ + T²·var v + (T - C)²·P⁻. `var_target` and `cross_cov` None: a target
    without noise (σ₂ = 0, c = 0), whose first two terms are zero and not computed."""
    t = np.asarray(total, dtype=np.float64)
    lag_a = np.asarray(lag, dtype=np.float64)
    p = np.asarray(prior_var, dtype=np.float64)
    calib = lag_a**2 * np.where(lag_a != 0, p, 0.0)  # 0 where L = 0, whatever P⁻ (inf)
    cov = np.asarray(cov_v, dtype=np.float64)
    # Tᵀ·Σ_v·T; of one reference T₁·Σ_v,11·T₁, the einsum's own product without its set-up
    if t.shape[-1] == 1:
        quad = (t * cov[..., 0] * t)[..., 0]
    else:
        quad = np.einsum("...i,...ij,...j->...", t, cov, t)
    if cross_cov is None:
        assert var_target is None
        return np.asarray(quad + calib)
    assert var_target is not None
    cross = np.asarray(cross_cov, dtype=np.float64)
    return np.asarray(np.asarray(var_target) - 2.0 * sum_last(t * cross) + quad + calib)
