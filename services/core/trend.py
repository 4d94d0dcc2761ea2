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


def _moved(state: TrendState, t_s: float) -> tuple[list[float], Array, Array]:
    """The sums about `t_s` instead of `state.t_s` (u' = u - d, d = t_s - state.t_s), new
    arrays (the state's are left as they are)."""
    d = t_s - state.t_s
    s0, s1, s2 = state.moments.tolist()
    moments = [s0, s1 - d * s0, s2 - 2.0 * d * s1 + d * d * s0]
    sums, noise = state.sums.copy(), state.noise.copy()
    if d:
        sums[1] -= d * sums[0]
        noise[2] += d * (d * noise[0] - 2.0 * noise[1])  # (from the old Σw²·var·u)
        noise[1] -= d * noise[0]
    return moments, sums, noise


def update(
    state: TrendState, value: Array, variance: Array, t_s: float, factor: float
) -> TrendState:
    """The sample `value` (of `variance`) at `t_s` taken in, the older ones' weights times λ
    (`factor`), the origin moved to `t_s` (a sample earlier than the latest keeps the origin)."""
    origin = max(t_s, state.t_s) if state.n else t_s
    moments, sums, noise = _moved(state, origin)
    u, lam = t_s - origin, factor
    s0, s1, s2 = moments
    sums *= lam
    sums[0] += value
    sums[1] += u * value
    noise *= lam * lam
    noise[0] += variance
    noise[1] += u * variance
    noise[2] += u * u * variance
    moments_now = np.array([lam * s0 + 1.0, lam * s1 + u, lam * s2 + u * u])
    return TrendState(origin, moments_now, sums, noise, state.n + 1)


def shifted(
    state: TrendState, offset: Array, slope: Array | None = None, at_s: float = 0.0
) -> TrendState:
    """Every sample less `offset` + `slope`·(t - `at_s`) (per channel): the line moved down by
    a line (by a constant, `offset`, without a slope). With u = t - t₀ about the state's origin
    that is c + e·u, c = offset + e·(t₀ - at_s), e = slope: Σw·ν less c·Σw + e·Σw·u, Σw·u·ν less
    c·Σw·u + e·Σw·u²."""
    s0, s1, s2 = state.moments.tolist()
    sums = state.sums.copy()
    if slope is None:
        sums[0] -= s0 * offset
        sums[1] -= s1 * offset
    else:
        c = offset + slope * (state.t_s - at_s)
        sums[0] -= s0 * c + s1 * slope
        sums[1] -= s1 * c + s2 * slope
    return TrendState(state.t_s, state.moments, sums, state.noise, state.n)


def predict(state: TrendState, t_s: float) -> tuple[Array, Array]:
    """The line's value at `t_s` and its variance (per channel); before any sample, 0 and inf.
    S is taken as singular (the constant level instead) when its determinant is below 1e-9 of
    Σw·Σw·u², the samples' times too close together to give a rate."""
    channels = state.sums.shape[1]
    if state.n == 0:
        return np.zeros(channels), np.full(channels, np.inf)
    s0, s1, s2 = state.moments.tolist()
    y0, y1 = state.sums
    v0, v1, v2 = state.noise
    det = s0 * s2 - s1 * s1
    if state.n < 2 or det <= 1e-9 * s0 * s2:
        return y0 / s0, v0 / (s0 * s0)
    u = t_s - state.t_s
    g0, g1 = (s2 - s1 * u) / det, (s0 * u - s1) / det
    return g0 * y0 + g1 * y1, g0 * g0 * v0 + 2.0 * g0 * g1 * v1 + g1 * g1 * v2
