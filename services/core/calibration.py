"""Real-time calibration operators D of eq. (5): δ̄₁(k) = D[δ₁(1), …, δ₁(k)].

Each operator estimates the reference's systematic error from its error sequence δ₁ (range in m,
bearing in rad(, elevation in rad) on a last axis; leading axes are a batch, e.g. Monte-Carlo
runs). Each is a frozen parameter object, its fields named as in a scenario's `[calibrator]`
entry, with pure functions on a small frozen state S (`Calibrator[S]`, the one interface):

- `init(shape)` -> state with no sample;
- `update(state, δ, var_δ, dt_s, geometry)` -> (state, Prior): takes one sample δ of stated
  variance var_δ, `dt_s` seconds after the previous one, at the reference plot's `Geometry`;
- `update_many(state, δ, Σ_v, dt_s, geometry)`: the M references' samples of one scan at once,
  fused by generalised least squares (their covariance Σ_v per channel), Prior per reference;
- `at(state, geometry)` -> (C·b, diag(C·P·Cᵀ)): the systematic error and its variance at plots of
  the given geometry; the per-channel operators here have C = I and ignore the geometry (the
  transfer's C = diag(c) of eqs. (7)-(9) is applied by the caller), a declared bias vector
  (`biasmodel.BiasModel`) has C its Jacobian at each plot;
- `estimate(state)` -> (b, var b) in the calibrator's own parameters (here: per channel);
- `time_offset_s(state)`: the radar clock's offset in use (0 here).

Every update has the form δ̄(k) = (1 - a)·δ̄⁻ + a·δ(k), where δ̄⁻ is the estimate from the samples
that stay in it without δ(k), of error variance P⁻. `Prior` reports (P⁻, a): the transfer needs both
for the minimum-variance gain and for the covariance of a corrected measurement (see `transfer`).
Variances come from the stated sample variances (known-variance formulas). Memory per channel is
O(1), except the sliding window's O(window).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cache
from typing import ClassVar, Generic, NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray

from errxfer.services.core.geometry import per_channel

Array = NDArray[np.float64]


class Prior(NamedTuple):
    """What one update did: P⁻ (variance of δ̄⁻; inf with no earlier sample) and the weight a."""

    variance: Array
    weight: Array


class Geometry(NamedTuple):
    """Where plots are: z (..., n) polar, and their polar rates ż (..., n) when known (the
    reference's, from its GPS velocity; None for other targets)."""

    z: Array
    rate: Array | None = None


@dataclass(frozen=True, slots=True)
class ParameterEstimate:
    """One declared bias parameter: its value, its variance, and whether it is in use."""

    value: float
    variance: float
    observable: bool


S = TypeVar("S")


class Calibrator(ABC, Generic[S]):
    """A real-time estimator D of the systematic error, eq. (5): the one calibrator interface."""

    kind: ClassVar[str]

    @abstractmethod
    def init(self, shape: tuple[int, ...]) -> S: ...

    @abstractmethod
    def update(
        self, state: S, delta: Array, variance: Array, dt_s: float, geometry: Geometry
    ) -> tuple[S, Prior]: ...

    def update_many(
        self, state: S, delta: Array, covariance: Array, dt_s: float, geometry: Geometry
    ) -> tuple[S, Prior]:
        """The M samples δᵢ (*B, M, n) of one scan as one: per channel the GLS mean of
        δᵢ = b + vᵢ, Cov(v) = Σ_v `covariance` (*B, n, M, M) (`gls_weights`),

            δ_s = wᵀ·δ,  w = Σ_v⁻¹·1 / (1ᵀ·Σ_v⁻¹·1),  var δ_s = 1 / (1ᵀ·Σ_v⁻¹·1),

        taken by `update` as one sample of that variance. Its weight a splits as aᵢ = a·wᵢ (the
        Prior's weight is (*B, M, n), its variance P⁻ (*B, n)): δ̄ = (1 - a)·δ̄⁻ + Σ aᵢ·δᵢ. N
        independent references of equal variance cut var δ_s, and so the estimate's, N-fold.
        One reference (M = 1) is its own GLS mean: w = 1, var δ_s = Σ_v, a₁ = a, no solve."""
        if delta.shape[-2] == 1:
            state, prior = self.update(
                state, delta[..., 0, :], covariance[..., 0, 0], dt_s, geometry
            )
            return state, Prior(prior.variance, prior.weight[..., None, :])
        w, var = gls_weights(covariance)
        fused = np.einsum("...cm,...mc->...c", w, delta)
        state, prior = self.update(state, fused, var, dt_s, geometry)
        return state, Prior(prior.variance, prior.weight[..., None, :] * w.swapaxes(-1, -2))

    @abstractmethod
    def estimate(self, state: S) -> tuple[Array, Array]: ...

    @abstractmethod
    def count(self, state: S) -> int:
        """Samples taken so far."""

    @property
    def needs_rates(self) -> bool:
        """Whether `update` uses the reference's polar rates (else `Geometry.rate` may be None)."""
        return False

    def at(self, state: S, geometry: Geometry) -> tuple[Array, Array]:
        """δ̄ and var δ̄ at plots z (*B, *M, n): the per-channel estimate (*B, n), C = I."""
        return _broadcast(*self.estimate(state), geometry.z)

    @property
    def uniform(self) -> bool:
        """Whether `at` is the per-channel `estimate` at every plot whatever its geometry (C = I),
        so that a scan's systematic part is the same for all its plots: unless `at` is
        overridden (a declared bias vector, C its Jacobian at each plot)."""
        return type(self).at is Calibrator.at

    def offsets(self, state: S) -> tuple[Array, Array]:
        """The constant offset per channel (range, bearing(, elevation)) and its variance."""
        return self.estimate(state)

    def parameters_state(self, state: S) -> dict[str, ParameterEstimate]:
        """Each declared bias parameter by name (none for the per-channel operators)."""
        return {}

    def time_offset_s(self, state: S) -> Array:
        """The radar clock's offset in use, s, per batch entry: 0 unless modelled."""
        return np.zeros(self.estimate(state)[0].shape[:-1])

    def process_variance(self, dt_s: float, channels: int) -> Array:
        """How far, in variance per channel, the modelled bias may move in dt_s: the process
        noise q·Δt of a random-walk bias, 0 for the constant bias the others assume."""
        return np.zeros(channels)


@dataclass(frozen=True, slots=True)
class ForgettingState:
    """Σ λ^(k-i) (A), Σ λ^(2(k-i))·var_i (B) and the weighted mean m, per channel."""

    weight_sum: Array
    variance_sum: Array
    mean: Array
    n: int


@dataclass(frozen=True)
class ExponentialForgetting(Calibrator[ForgettingState]):
    """Weighted mean with exponential forgetting factor λ ∈ (0, 1].

        δ̄(k) = Σᵢ λ^(k-i)·δ(i) / Σᵢ λ^(k-i)
        A(k) = λ·A(k-1) + 1,   a = 1/A(k),   δ̄(k) = δ̄(k-1) + a·(δ(k) - δ̄(k-1))
        B(k) = λ²·B(k-1) + var(k),   var δ̄(k) = B(k) / A(k)²

    The effective memory is 1/(1 - λ) samples; λ = 1 is the cumulative mean.
    """

    factor: float = 0.98
    kind: ClassVar[str] = "forgetting"

    def __post_init__(self) -> None:
        if not 0.0 < self.factor <= 1.0:
            raise ValueError(f"forgetting factor must be in (0, 1], got {self.factor}")

    def init(self, shape: tuple[int, ...]) -> ForgettingState:
        z = np.zeros(shape)
        return ForgettingState(weight_sum=z, variance_sum=z, mean=z, n=0)

    def update(
        self,
        state: ForgettingState,
        delta: Array,
        variance: Array,
        dt_s: float,
        geometry: Geometry | None = None,
    ) -> tuple[ForgettingState, Prior]:
        lam = self.factor
        a, b = state.weight_sum, state.variance_sum
        if lam != 1.0:  # (λ = 1, the cumulative mean: λ·A and λ²·B are A and B)
            a, b = lam * a, lam**2 * b
        weight_sum = a + 1.0
        weight = 1.0 / weight_sum
        mean = state.mean + weight * (delta - state.mean)
        variance_sum = b + variance
        new = ForgettingState(weight_sum, variance_sum, mean, state.n + 1)
        return new, Prior(variance=self.estimate(state)[1], weight=weight)

    def estimate(self, state: ForgettingState) -> tuple[Array, Array]:
        """δ̄ and var δ̄ = B/A² (inf before the first sample; A >= 1 after it)."""
        if state.n == 0:
            return state.mean, np.full(state.mean.shape, np.inf)
        return state.mean, state.variance_sum / np.square(state.weight_sum)

    def time_offset_s(self, state: ForgettingState) -> Array:
        return np.zeros(state.mean.shape[:-1])

    def count(self, state: ForgettingState) -> int:
        return state.n


@dataclass(frozen=True)
class CumulativeMean(ExponentialForgetting):
    """Cumulative mean δ̄(k) = (1/k)·Σᵢ δ(i), var δ̄(k) = Σᵢ var(i) / k²: forgetting with λ = 1.

    The right operator for a constant systematic error, as in the paper's experiment.
    """

    factor: float = field(default=1.0, init=False)
    kind: ClassVar[str] = "cumulative"


@dataclass(frozen=True, slots=True)
class WindowState:
    """A ring of the last `length` samples and their variances; `n` samples taken in all."""

    deltas: Array
    variances: Array
    n: int


@dataclass(frozen=True)
class SlidingWindowMean(Calibrator[WindowState]):
    """Mean of the last L samples: δ̄(k) = (1/m)·Σ δ(i) over i in the window, m = min(k, L).

    var δ̄(k) = Σ var(i) / m²,   a = 1/m,   δ̄⁻ = mean of the m - 1 samples that stay.
    """

    length: int = 50
    kind: ClassVar[str] = "window"

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"window length must be >= 1, got {self.length}")

    def init(self, shape: tuple[int, ...]) -> WindowState:
        z = np.zeros((self.length, *shape))
        return WindowState(deltas=z, variances=z, n=0)

    def _kept(self, n: int) -> int:
        return min(n, self.length)

    def update(
        self,
        state: WindowState,
        delta: Array,
        variance: Array,
        dt_s: float,
        geometry: Geometry | None = None,
    ) -> tuple[WindowState, Prior]:
        slot = state.n % self.length
        deltas = state.deltas.copy()
        variances = state.variances.copy()
        deltas[slot] = delta
        variances[slot] = variance
        m = self._kept(state.n + 1)
        # The samples that stay besides the new one: the window minus the slot just overwritten.
        stay = m - 1
        stay_var = variances[:m].sum(axis=0) - variance
        prior_var = stay_var / stay**2 if stay else np.full_like(variance, np.inf)
        weight = np.full_like(variance, 1.0 / m)
        return WindowState(deltas, variances, state.n + 1), Prior(prior_var, weight)

    def estimate(self, state: WindowState) -> tuple[Array, Array]:
        m = self._kept(state.n)
        if m == 0:
            shape = state.deltas.shape[1:]
            return np.zeros(shape), np.full(shape, np.inf)
        return state.deltas[:m].mean(axis=0), state.variances[:m].sum(axis=0) / m**2

    def time_offset_s(self, state: WindowState) -> Array:
        return np.zeros(state.deltas.shape[1:-1])

    def count(self, state: WindowState) -> int:
        return state.n


@dataclass(frozen=True, slots=True)
class KalmanState:
    """Bias estimate b, its variance P, per channel."""

    bias: Array
    variance: Array
    n: int


@dataclass(frozen=True)
class RandomWalkKalman(Calibrator[KalmanState]):
    """Kalman filter on a random-walk bias, one scalar filter per channel.

        model:    b(k) = b(k-1) + w,  w ~ N(0, q·Δt);   δ(k) = b(k) + v,  v ~ N(0, var δ(k))
        predict:  P⁻ = P + q·Δt
        update:   a = K = P⁻ / (P⁻ + var δ),  b = b + K·(δ - b),  P = (1 - K)·P⁻

    The process noise q is per channel, `q_range_m2_per_s` and `q_bearing_rad2_per_s`; the prior's
    sigmas are `initial_sigma_range_m` and `initial_sigma_bearing_rad` (a 3-D radar's elevation
    takes the bearing's values). q = 0 is the constant bias, where the filter tends to the
    inverse-variance weighted mean.
    """

    q_range_m2_per_s: float = 1e-2
    q_bearing_rad2_per_s: float = 1e-12
    initial_sigma_range_m: float = 1e3
    initial_sigma_bearing_rad: float = 1e-1
    kind: ClassVar[str] = "kalman"

    def __post_init__(self) -> None:
        if min(self.process_noise) < 0 or min(self.initial_sigma) <= 0:
            raise ValueError(
                f"process noise must be >= 0 and initial sigma > 0, got {self.process_noise}, "
                f"{self.initial_sigma}"
            )

    @property
    def process_noise(self) -> tuple[float, float]:
        """q per channel (range, bearing), m²/s and rad²/s."""
        return (self.q_range_m2_per_s, self.q_bearing_rad2_per_s)

    @property
    def initial_sigma(self) -> tuple[float, float]:
        """The prior's sigma per channel (range, bearing), m and rad."""
        return (self.initial_sigma_range_m, self.initial_sigma_bearing_rad)

    def init(self, shape: tuple[int, ...]) -> KalmanState:
        p0 = np.broadcast_to(np.square(per_channel(self.initial_sigma, shape[-1])), shape).copy()
        return KalmanState(bias=np.zeros(shape), variance=p0, n=0)

    def update(
        self,
        state: KalmanState,
        delta: Array,
        variance: Array,
        dt_s: float,
        geometry: Geometry | None = None,
    ) -> tuple[KalmanState, Prior]:
        if dt_s < 0:
            raise ValueError(f"time step must be >= 0, got {dt_s}")
        p_prior = state.variance + self.process_variance(dt_s, state.variance.shape[-1])
        gain = p_prior / (p_prior + variance)
        bias = state.bias + gain * (delta - state.bias)
        new = KalmanState(bias=bias, variance=(1.0 - gain) * p_prior, n=state.n + 1)
        return new, Prior(variance=p_prior, weight=gain)

    def estimate(self, state: KalmanState) -> tuple[Array, Array]:
        return state.bias, state.variance

    def time_offset_s(self, state: KalmanState) -> Array:
        return np.zeros(state.bias.shape[:-1])

    def process_variance(self, dt_s: float, channels: int) -> Array:
        return _per_channel(self.process_noise, channels) * dt_s

    def count(self, state: KalmanState) -> int:
        return state.n


@cache
def _per_channel(values: tuple[float, float], n: int) -> Array:
    """`per_channel` of a configured (range, bearing) pair, made once per pair and n (read-only)."""
    out = per_channel(values, n)
    out.flags.writeable = False
    return out


def gls_weights(covariance: Array) -> tuple[Array, Array]:
    """The GLS weights w = Σ⁻¹·1 / (1ᵀ·Σ⁻¹·1) (..., M) of M samples of one quantity with
    covariance Σ (..., M, M), and the variance 1 / (1ᵀ·Σ⁻¹·1) (...) of their mean wᵀ·δ."""
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape[-1] == 1:  # one sample: Σ⁻¹·1 = 1/Σ, the 1 x 1 solve's own quotient
        x = np.divide(1.0, cov[..., 0])
    else:
        x = np.linalg.solve(cov, np.ones((*cov.shape[:-1], 1)))[..., 0]
    total = x.sum(axis=-1)
    return x / total[..., None], 1.0 / total


def _broadcast(est: Array, var: Array, z: Array) -> tuple[Array, Array]:
    """Per-channel estimates (*B, n) over plots z (*B, *M, n)."""
    if est.ndim == 1:  # one sensor: its estimate at every plot
        shape = np.shape(z)
    else:
        lead, n = (1,) * (np.ndim(z) - est.ndim), est.shape[-1]
        est, var = est.reshape(*est.shape[:-1], *lead, n), var.reshape(*var.shape[:-1], *lead, n)
        shape = np.broadcast_shapes(np.shape(z), est.shape)
    out = np.empty((2, *shape))
    out[0], out[1] = est, var
    return out[0], out[1]
