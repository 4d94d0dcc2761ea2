"""A declared bias vector per sensor, beyond the paper's offsets: its Jacobian C and its estimator.

The paper's model is an offset per channel, with C = I. The biases that radar registration
tools estimate also include a range gain and a clock offset; a subset of

    range_offset_m     δr += b                      column [1, 0(, 0)]
    bearing_offset_rad δθ += b                      column [0, 1(, 0)]
    elevation_offset_rad δφ += b (3-D radars)       column [0, 0, 1]
    range_gain         δr += g·r                    column [r, 0(, 0)]
    time_offset_s     the radar stamps a plot τ late: z(t) = h(x(t - τ)) ≈ h(x(t)) - τ·ḣ,
                      column -ḣ = -(ṙ, θ̇(, φ̇)), the target's polar rates

gives a plot's systematic error C(z, ż)·b, where C is the Jacobian of the plot's error with respect
to b at the plot's own geometry. A range gain measured on the reference at one range therefore
transfers to a target at another range as g·r₂, not as the reference's g·r₁; a time offset is
removed from every plot's stamp (t - τ), which is right at any target speed, unknown as it is.

`BiasModel` estimates b from the reference's errors δ₁ = C₁·b + v by weighted least squares
(with forgetting, for a slowly changing b). A parameter is used only once the data resolve it:
its conditional Fisher information given the parameters already in use (the Schur complement of
the data's information Σ C₁ᵀ·W·C₁, without the priors) must bring its variance below
`observable_ratio` of its prior's. Until then it is held at its prior value (0): a range gain
needs a spread in range (at one range, gain and offset are one number), a time offset a change in
the reference's polar rates (flying straight at a constant rate, τ·ḣ is one more offset). One scan
resolves neither, whatever the priors. The offsets are always
in use. Leading axes are a batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from errxfer.services.core.calibration import (
    Calibrator,
    Geometry,
    ParameterEstimate,
    Prior,
    gls_weights,
)

Array = NDArray[np.float64]


class Parameter(StrEnum):
    RANGE_OFFSET = "range_offset_m"
    BEARING_OFFSET = "bearing_offset_rad"
    ELEVATION_OFFSET = "elevation_offset_rad"
    RANGE_GAIN = "range_gain"
    TIME_OFFSET = "time_offset_s"


OFFSETS = (Parameter.RANGE_OFFSET, Parameter.BEARING_OFFSET)
DEFAULT_SIGMA = {
    Parameter.RANGE_OFFSET: 1e3,
    Parameter.BEARING_OFFSET: 0.1,
    Parameter.ELEVATION_OFFSET: 0.1,
    Parameter.RANGE_GAIN: 0.05,
    Parameter.TIME_OFFSET: 5.0,
}


def jacobian(parameters: tuple[Parameter, ...], z: Array, rate: Array | None) -> Array:
    """C = ∂(plot error)/∂b at plots z (..., n) with polar rates ż (..., n): (..., n, p).

    An elevation offset's column is 0 for a 2-D radar (never observable there: it stays held).

    Without rates (a target other than the reference) the time offset's column is 0: its share
    is removed from the stamp instead."""
    z = np.asarray(z, dtype=np.float64)
    cols = []
    for p in parameters:
        col = np.zeros_like(z)
        if p is Parameter.RANGE_OFFSET:
            col[..., 0] = 1.0
        elif p is Parameter.BEARING_OFFSET:
            col[..., 1] = 1.0
        elif p is Parameter.ELEVATION_OFFSET:
            if z.shape[-1] == 3:
                col[..., 2] = 1.0
        elif p is Parameter.RANGE_GAIN:
            col[..., 0] = z[..., 0]
        elif rate is not None:
            col = -np.broadcast_to(np.asarray(rate, dtype=np.float64), z.shape)
        cols.append(col)
    return np.stack(cols, axis=-1)


@dataclass(frozen=True, slots=True)
class BiasModelState:
    """The data's information Σ λ^(k-i)·Cᵢᵀ·Wᵢ·Cᵢ (..., p, p) and Σ λ^(k-i)·Cᵢᵀ·Wᵢ·δᵢ (..., p),
    the parameters in use (..., p) and the samples taken."""

    information: Array
    weighted: Array
    in_use: NDArray[np.bool_]
    n: int


@dataclass(frozen=True)
class BiasModel(Calibrator[BiasModelState]):
    """Weighted least squares of the declared bias vector over the reference's errors, with
    exponential forgetting λ and a zero-mean prior of `initial_sigma` (module docstring).

    In information form, so that a parameter that becomes observable takes its share of the
    samples taken before (a held gain's share of the range error is not left in the offset):

        J = λ·J + Cᵀ·W·C,  y = λ·y + Cᵀ·W·δ,  P = (J_SS + P₀⁻¹)⁻¹,  b_S = P·y_S

    over the parameters S in use, the others held at 0. `estimate` is in parameter space,
    `at(state, geometry)` in a plot's channels, through the Jacobian C at the plot's geometry."""

    parameters: tuple[Parameter, ...] = OFFSETS
    initial_sigma: tuple[float, ...] | None = None  # per parameter; DEFAULT_SIGMA by default
    forgetting: float = 1.0
    observable_ratio: float = 4e-4
    kind: ClassVar[str] = "bias_model"
    _sigma: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        params = tuple(Parameter(p) for p in self.parameters)
        object.__setattr__(self, "parameters", params)
        if self.initial_sigma is not None:
            object.__setattr__(self, "initial_sigma", tuple(self.initial_sigma))
        if not set(OFFSETS) <= set(params) or len(set(params)) != len(params):
            raise ValueError(f"declare both offsets, once each, and any others: got {params}")
        sigma = self.initial_sigma or tuple(DEFAULT_SIGMA[q] for q in params)
        if len(sigma) != len(params) or min(sigma) <= 0:
            raise ValueError(f"give {len(params)} initial sigmas > 0, got {sigma}")
        if not 0 < self.forgetting <= 1 or not 0 < self.observable_ratio < 1:
            raise ValueError("forgetting must be in (0, 1] and observable_ratio in (0, 1)")
        object.__setattr__(self, "_sigma", np.asarray(sigma, dtype=np.float64))

    @property
    def needs_rates(self) -> bool:
        """A time offset's column is the reference's polar rates."""
        return Parameter.TIME_OFFSET in self.parameters

    def index(self, parameter: Parameter) -> int | None:
        return self.parameters.index(parameter) if parameter in self.parameters else None

    def init(self, shape: tuple[int, ...]) -> BiasModelState:
        batch, p = shape[:-1], len(self.parameters)
        in_use = np.array([q in OFFSETS for q in self.parameters])
        return BiasModelState(
            information=np.zeros((*batch, p, p)),
            weighted=np.zeros((*batch, p)),
            in_use=np.broadcast_to(in_use, (*batch, p)).copy(),
            n=0,
        )

    def _covariance(self, information: Array, in_use: NDArray[np.bool_]) -> Array:
        """(J_SS + P₀⁻¹)⁻¹, with the held parameters known exactly (variance 0)."""
        prior = 1.0 / self._sigma**2
        both = in_use[..., :, None] & in_use[..., None, :]
        precision = np.where(in_use, prior, 1e30)
        cov = np.linalg.inv(information * both + precision[..., :, None] * np.eye(len(prior)))
        return np.asarray(cov * both, dtype=np.float64)

    def observable(self, information: Array, in_use: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Parameters in use after adding, one by one in declared order, each that the data
        resolve with the others in use estimated beside it.

        Parameter i's conditional Fisher information given the set S in use is the Schur
        complement of the data's information J (no prior: a wide prior on an offset must not
        make a gain look resolved), I_i|S = J_ii - J_iS·J_SS⁻¹·J_Si, and 1/I_i|S is the variance
        the samples alone leave it; it is used once that is below `observable_ratio` of its
        prior's. A column that the others' span (a gain at one range, or a clock offset whose
        rates stay constant) gives I_i|S = 0: held for ever, whatever the prior. J is scaled by
        the prior sigmas first, so that the test is in prior units and well conditioned."""
        sigma = self._sigma
        scaled = information * sigma[:, None] * sigma[None, :]
        eye = np.eye(len(sigma), dtype=bool)
        use = np.array(in_use, dtype=bool)
        for i in range(len(self.parameters)):
            others = use.copy()
            others[..., i] = False
            both = others[..., :, None] & others[..., None, :]
            j_ss = np.where(both, scaled, 0.0) + (eye & ~others[..., None, :])
            j_si = np.where(others, scaled[..., :, i], 0.0)
            explained = np.einsum(
                "...i,...i->...", j_si, (np.linalg.pinv(j_ss) @ j_si[..., None])[..., 0]
            )
            resolved = (scaled[..., i, i] - explained) * self.observable_ratio > 1.0
            use[..., i] |= resolved
        return use

    def update(
        self,
        state: BiasModelState,
        delta: Array,
        variance: Array,
        dt_s: float,
        geometry: Geometry,
    ) -> tuple[BiasModelState, Prior]:
        """One sample δ at the reference's geometry, of Jacobian C₁ = `jacobian(z₁, ż₁)`: the
        one-reference case of `update_many`."""
        rate = None if geometry.rate is None else geometry.rate[..., None, :]
        var = np.asarray(variance, dtype=np.float64)
        state, prior = self.update_many(
            state,
            np.asarray(delta)[..., None, :],
            var[..., None, None],
            dt_s,
            Geometry(np.asarray(geometry.z)[..., None, :], rate),
        )
        return state, Prior(prior.variance, prior.weight[..., 0, :])

    def update_many(
        self,
        state: BiasModelState,
        delta: Array,
        covariance: Array,
        dt_s: float,
        geometry: Geometry,
    ) -> tuple[BiasModelState, Prior]:
        """The M references' samples δᵢ (*B, M, n) of one scan, each at its own geometry, of
        Jacobian C₁ⁱ (*B, M, n, p), in one information update whitened by Σ_v (*B, n, M, M) per
        channel (the channels' errors are independent): with Hc (M, p) the rows of channel c,

            J = λ·J + Σ_c Hcᵀ·Σ_c⁻¹·Hc,   y = λ·y + Σ_c Hcᵀ·Σ_c⁻¹·δ_c.

        The Prior is then that of the GLS point of the scan, per channel: the estimate
        δ̄ = Σᵢ wᵢ·C₁ⁱ·b with the GLS weights w of Σ_c (`gls_weights`). Its prior variance is
        P⁻ = wᵀ·Hc·P⁻_b·Hcᵀ·w / λ and its weight on δⱼ is aⱼ = (Σ_c⁻¹·Hc·P_b·Hcᵀ·w)ⱼ, P_b the
        parameters' covariance before and after. The random transfer reads it as it reads a
        per-channel operator's (first order in the spread of the C₁ⁱ); one reference: P⁻ =
        diag(C₁·P⁻_b·C₁ᵀ)/λ and a = diag(C₁·P_b·C₁ᵀ)/var v."""
        h = np.moveaxis(jacobian(self.parameters, geometry.z, geometry.rate), -2, -3)
        cov = np.asarray(covariance, dtype=np.float64)
        w_inv = np.linalg.inv(cov)
        lam = self.forgetting
        information = lam * state.information + np.einsum(
            "...cmp,...cmk,...ckq->...pq", h, w_inv, h
        )
        weighted = lam * state.weighted + np.einsum(
            "...cmp,...cmk,...kc->...p", h, w_inv, np.asarray(delta, dtype=np.float64)
        )
        in_use = self.observable(information, state.in_use)
        p_prior = self._covariance(lam * state.information, in_use)
        p_post = self._covariance(information, in_use)
        w, _ = gls_weights(cov)
        hw = np.einsum("...cm,...cmp->...cp", w, h)
        prior = Prior(
            variance=np.einsum("...cp,...pq,...cq->...c", hw, p_prior, hw) / lam,
            weight=np.einsum("...cmk,...ckp,...pq,...cq->...mc", w_inv, h, p_post, hw),
        )
        return BiasModelState(information, weighted, in_use, state.n + 1), prior

    def estimate(self, state: BiasModelState) -> tuple[Array, Array]:
        """b and the variance of each parameter (held ones: 0, and their prior's variance)."""
        cov = self._covariance(state.information, state.in_use)
        bias = (cov @ state.weighted[..., None])[..., 0]
        var = np.where(state.in_use, np.diagonal(cov, axis1=-2, axis2=-1), self._sigma**2)
        return bias, var

    def at(self, state: BiasModelState, geometry: Geometry) -> tuple[Array, Array]:
        """The systematic error C·b at plots z (*B, *M, n) of Jacobian C (*B, *M, n, p), and its
        variance diag(C·P·Cᵀ), over the parameters in use; B is the state's batch shape. Without
        rates (a target other than the reference) the time offset's share is 0: it is removed
        from the plot's stamp instead (`time_offset_s`)."""
        c = jacobian(self.parameters, geometry.z, geometry.rate)
        cov = self._covariance(state.information, state.in_use)
        bias = (cov @ state.weighted[..., None])[..., 0]
        extra = (1,) * (c.ndim - 2 - (bias.ndim - 1))
        b = bias.reshape(*bias.shape[:-1], *extra, bias.shape[-1])
        p = cov.reshape(*cov.shape[:-2], *extra, *cov.shape[-2:])
        offset = (c @ b[..., None])[..., 0]
        var = np.diagonal(c @ p @ np.swapaxes(c, -1, -2), axis1=-2, axis2=-1)
        return offset, var.copy()

    def offsets(self, state: BiasModelState) -> tuple[Array, Array]:
        """The range and bearing offsets (and the elevation's, if declared) and their variances."""
        est, var = self.estimate(state)
        i = [self.parameters.index(p) for p in OFFSETS]
        if Parameter.ELEVATION_OFFSET in self.parameters:
            i.append(self.parameters.index(Parameter.ELEVATION_OFFSET))
        return est[..., i], var[..., i]

    def parameters_state(self, state: BiasModelState) -> dict[str, ParameterEstimate]:
        """Each declared parameter's value, variance and whether it is in use (unbatched)."""
        est, var = self.estimate(state)
        return {
            str(p): ParameterEstimate(float(est[i]), float(var[i]), bool(state.in_use[i]))
            for i, p in enumerate(self.parameters)
        }

    def time_offset_s(self, state: BiasModelState) -> Array:
        """τ in use (0 while held or undeclared)."""
        i = self.index(Parameter.TIME_OFFSET)
        if i is None:
            return np.zeros(state.weighted.shape[:-1])
        return np.asarray(self.estimate(state)[0][..., i])

    def count(self, state: BiasModelState) -> int:
        return state.n
