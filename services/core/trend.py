"""The level of a sequence of samples as a local linear trend: a straight line fitted by least
squares with exponential forgetting, and its value predicted at a later time with its variance.

Samples νᵢ (per channel) at times tᵢ, of variance varᵢ, weighted wᵢ = λ^(k-i) (the memory is
1/(1 - λ) samples, as `ExponentialForgetting`'s); with u = t - t₀ about the latest sample's time
t₀, the line m(u) = a + b·u minimises Σ wᵢ (νᵢ - a - b·uᵢ)²:

    S = [[Σw, Σw·u], [Σw·u, Σw·u²]],   Y = [Σw·ν, Σw·u·ν],   [a, b] = S⁻¹ Y

and its value at u, m(u) = gᵀ Y with g = S⁻¹ [1, u], has the variance

    var m(u) = gᵀ V g,   V = [[Σw²·var, Σw²·var·u], [Σw²·var·u, Σw²·var·u²]]

(the samples' own variances, exact whatever the weights). With one sample, or all at one time
(S singular), the line is the constant level a = Σw·ν / Σw of variance Σw²·var / (Σw)²: the
exponentially forgotten mean. A level that follows a drift at its rate has no lag behind a
smooth drift (a ramp is followed exactly, a curve to second order), while a step between two
samples is as far off the line as off a constant.

Moving the origin to a later sample's time (u' = u - d) is a linear map of the sums, and a
shift of every sample by c + e·u (ν' = ν - c - e·u) takes c·Σw + e·Σw·u from Σw·ν and
c·Σw·u + e·Σw·u² from Σw·u·ν: so the state is the sums alone, updated in O(1) a sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from errxfer.services.core.calibration import Array


@dataclass(frozen=True, slots=True)
class TrendState:
    """The weighted sums about `t_s`, the latest sample's time: `moments` (3,) Σw, Σw·u, Σw·u²;
    `sums` (2, n) Σw·ν, Σw·u·ν; `noise` (3, n) Σw²·var, Σw²·var·u, Σw²·var·u²; `n` samples."""

    t_s: float
    moments: Array
    sums: Array
    noise: Array
    n: int

    @classmethod
    def empty(cls, channels: int) -> TrendState:
        return cls(0.0, np.zeros(3), np.zeros((2, channels)), np.zeros((3, channels)), 0)

    @classmethod
    def constant(
        cls, t_s: float, weight_sum: float, variance_sum: Array, mean: Array, n: int
    ) -> TrendState:
        """A level with no trend: the exponentially forgotten mean `mean` of weight Σw and
        variance sum Σw²·var (`ForgettingState`'s A, B), as at `t_s`."""
        channels = len(mean)
        sums = np.zeros((2, channels))
        sums[0] = weight_sum * np.asarray(mean)
        noise = np.zeros((3, channels))
        noise[0] = variance_sum
        return cls(t_s, np.array([weight_sum, 0.0, 0.0]), sums, noise, n)


def update(
    state: TrendState, value: Array, variance: Array, t_s: float, factor: float
) -> TrendState:
    """The sample `value` (of `variance`) at `t_s` taken in, the older ones' weights times λ
    (`factor`), the origin moved to `t_s` (a sample earlier than the latest keeps the origin).

    Moving the origin by d (u' = u - d) maps [Σw, Σw·u, Σw·u²], and Σw²·var·[1, u, u²] alike,
    by Q = [[1, 0, 0], [-d, 1, 0], [d², -2d, 1]], and [Σw·ν, Σw·u·ν] by its upper block
    [[1, 0], [-d, 1]]; every older weight is then times λ (w² times λ²), and the sample adds
    its own, w = 1 at u = t_s - origin: [1, u, u²] to the moments, [1, u]·ν to the sums,
    [1, u, u²]·var to the noise. Each is one product of a small matrix and one outer product,
    whatever the channels."""
    origin = max(t_s, state.t_s) if state.n else t_s
    d, u, lam = origin - state.t_s, t_s - origin, factor
    s0, s1, s2 = state.moments.tolist()
    m1, m2 = s1 - d * s0, s2 - 2.0 * d * s1 + d * d * s0  # Q [Σw, Σw·u, Σw·u²]
    powers = (1.0, u, u * u)
    moments = np.array([lam * s0 + 1.0, lam * m1 + u, lam * m2 + u * u])
    sums = np.dot([[lam, 0.0], [-lam * d, lam]], state.sums)
    sums += np.multiply.outer(powers[:2], value)
    w2 = lam * lam
    noise = np.dot(
        [[w2, 0.0, 0.0], [-w2 * d, w2, 0.0], [w2 * d * d, -2.0 * w2 * d, w2]], state.noise
    )
    noise += np.multiply.outer(powers, variance)
    return TrendState(origin, moments, sums, noise, state.n + 1)


def shifted(
    state: TrendState, offset: Array, slope: Array | None = None, at_s: float = 0.0
) -> TrendState:
    """Every sample less `offset` + `slope`·(t - `at_s`) (per channel): the line moved down by
    a line (by a constant, `offset`, without a slope). With u = t - t₀ about the state's origin
    that is c + e·u, c = offset + e·(t₀ - at_s), e = slope: [Σw·ν, Σw·u·ν] less
    [[Σw, Σw·u], [Σw·u, Σw·u²]] [c, e] (less [Σw, Σw·u] c without a slope)."""
    s0, s1, s2 = state.moments.tolist()
    if slope is None:
        sums = state.sums - np.multiply.outer((s0, s1), offset)
    else:
        c = offset + slope * (state.t_s - at_s)
        sums = state.sums - np.dot([[s0, s1], [s1, s2]], np.array([c, slope]))
    return TrendState(state.t_s, state.moments, sums, state.noise, state.n)


def predict(state: TrendState, t_s: float) -> tuple[Array, Array]:
    """The line's value at `t_s` and its variance (per channel); before any sample, 0 and inf.
    S is taken as singular (the constant level instead) when its determinant is below 1e-9 of
    Σw·Σw·u², the samples' times too close together to give a rate. The value is gᵀ Y and its
    variance gᵀ V g = [g₀², 2·g₀·g₁, g₁²] · Σw²·var·[1, u, u²], each one product."""
    channels = state.sums.shape[1]
    if state.n == 0:
        return np.zeros(channels), np.full(channels, np.inf)
    s0, s1, s2 = state.moments.tolist()
    det = s0 * s2 - s1 * s1
    if state.n < 2 or det <= 1e-9 * s0 * s2:
        return state.sums[0] / s0, state.noise[0] / (s0 * s0)
    u = t_s - state.t_s
    g0, g1 = (s2 - s1 * u) / det, (s0 * u - s1) / det
    return np.dot((g0, g1), state.sums), np.dot((g0 * g0, 2.0 * g0 * g1, g1 * g1), state.noise)
