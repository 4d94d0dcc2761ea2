"""The per-scan step: state + one scan's plots + its references -> new state + corrected plots.

`step` is the one function that both the offline experiment (batched over Monte-Carlo runs) and the
streaming correction service (one sensor, one scan) call. Arrays may carry any leading batch shape
B: the scan's M references are (*B, M, n) (`reference.stack_references`; M = 1 is the paper's
one reference), the scan's plots (*B, N, n), with n = 2 channels (range, bearing) or 3 (and
elevation, for a 3-D radar).

At each scan with references (the paper's steps 2-7; `calibrate` does 2-4, `apply` 5-7):
  δ₁ⁱ from eq. (4) -> one D update with all of them, eq. (5) -> ε₁ⁱ, eq. (6) -> δ̄₂ = C·δ̄₁,
  eq. (7) -> ε₂ = Σ Gᵢ·ε₁ⁱ, eq. (11) -> ẑ₂ = z₂ - δ̄₂ - ε₂, eq. (13), with var E from `transfer`.
Without a reference: `bias_only`, ẑ₂ = z₂ - C·δ̄₁ with var σ₂² + C²·var δ̄₁; before any
calibration: `uncorrected`, ẑ₂ = z₂ with var σ₂². With two references or more,
`leave_one_out` corrects each from the others: a sample of the correction's error, truth-free.

The calibrator is any `calibration.Calibrator[S]`: one of the paper's per-channel operators D, or
a declared bias vector (`biasmodel.BiasModel`), whose own C is the Jacobian at each plot's
geometry rather than I. Each is given the reference's geometry when it updates and the plots'
geometry when it is read (`at`), and takes from it what it needs; the transfer's C = diag(c) of
eqs. (7)-(9) is applied on top, to the systematic part (`systematic_at`) and in the random gain.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from errxfer.services.core import transfer as tr
from errxfer.services.core.calibration import Calibrator, Geometry
from errxfer.services.core.geometry import cartesian_to_polar, per_channel, plot_to_cartesian
from errxfer.services.core.reference import Reference, reference_error

Array = NDArray[np.float64]
S = TypeVar("S")


class Status(StrEnum):
    CORRECTED = "corrected"  # systematic and random transfer from this scan's reference
    BIAS_ONLY = "bias_only"  # no usable reference this scan: systematic transfer only
    UNCORRECTED = "uncorrected"  # no calibration yet: the plot as measured


@dataclass(frozen=True)
class TransferConfig(Generic[S]):
    """How errors are transferred. Exactly one of `rho` and `alpha_per_m` is given, per channel;
    `c` is C = diag(C_r, C_θ) of eqs. (7)-(9), on top of the calibrator's own C."""

    calibrator: Calibrator[S]
    gain: tr.Gain = tr.Gain.PAPER
    correlation: tr.CorrelationModel = tr.CorrelationModel.VARIANCE_SHARE
    rho: tuple[float, float] | None = (0.9, 0.9)
    alpha_per_m: tuple[float, float] | None = None
    c: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        if (self.rho is None) == (self.alpha_per_m is None):
            raise ValueError("give exactly one of rho and alpha_per_m")
        if self.rho is not None and not all(0.0 <= r <= 1.0 for r in self.rho):
            raise ValueError(f"rho must be in [0, 1], got {self.rho}")
        if self.alpha_per_m is not None and not all(
            np.isfinite(a) and a >= 0 for a in self.alpha_per_m
        ):
            raise ValueError(f"alpha must be finite and >= 0, got {self.alpha_per_m}")

    def rho_at(self, d: Array, n: int) -> Array:
        """ρ (..., n) at distances d (...): fixed, or eq. (1)."""
        if self.rho is not None:
            return np.broadcast_to(per_channel(self.rho, n), (*d.shape, n)).copy()
        assert self.alpha_per_m is not None
        return tr.correlation_from_distance(d, per_channel(self.alpha_per_m, n))


def distance_m(points_m: Array, reference: Reference) -> Array:
    """Distances (*B, N, M) from points (*B, N, n) (Cartesian, m) to the references' GPS
    positions (*B, M, m), over the points' n axes (a 2-D radar's: horizontal)."""
    n = points_m.shape[-1]
    gps = reference.gps_m[..., :n]
    return np.asarray(np.linalg.norm(points_m[..., :, None, :] - gps[..., None, :, :], axis=-1))


def reference_covariance(config: TransferConfig[S], reference: Reference, var_v: Array) -> Array:
    """Σ_v (*B, n, M, M) of the references' vᵢ = nᵢ - gᵢ per channel: var vᵢ (*B, M, n) on the
    diagonal, κ(ρ(dᵢⱼ))·σᵢ·σⱼ off it, dᵢⱼ between their GPS positions (GPS errors independent)."""
    n = reference.z.shape[-1]
    rho = config.rho_at(distance_m(reference.gps_m[..., :n], reference), n)
    kappa = tr.correlation_coefficient(rho, config.correlation)
    cov = kappa * reference.sigma[..., :, None, :] * reference.sigma[..., None, :, :]
    cov = np.moveaxis(cov, -1, -3).copy()
    m = var_v.shape[-2]
    cov[..., np.arange(m), np.arange(m)] = np.swapaxes(var_v, -1, -2)
    return cov


def systematic_at(config: TransferConfig[S], calibration: S, z: Array) -> tuple[Array, Array]:
    """δ̄₂ = C·δ̄₁, eqs. (7)-(9), the systematic error the calibration gives plots z (..., n), and
    its variance C²·var δ̄₁, with C = diag(c) on the calibrator's own δ̄₁ at the plots' geometry
    (the paper's offsets: the same for every plot; a declared bias vector: C₁·b with C₁ its
    Jacobian at each plot; a target's time offset is removed from its stamp instead)."""
    own, var = config.calibrator.at(calibration, Geometry(z))
    c = per_channel(config.c, np.shape(z)[-1])
    return tr.transfer_systematic(c, own), c**2 * var


def at_reference(
    config: TransferConfig[S], calibration: S, z: Array, rate: Array | None
) -> tuple[Array, Array]:
    """δ̄₁, the systematic error at reference plots z (..., n) moving at polar rates `rate`."""
    return config.calibrator.at(calibration, Geometry(z, rate))


@dataclass(frozen=True, slots=True)
class SensorState(Generic[S]):
    """One sensor's calibration state and the time of its last reference sample."""

    calibration: S
    last_update_s: float | None = None


def initial_state(
    config: TransferConfig[S], batch_shape: tuple[int, ...] = (), channels: int = 2
) -> SensorState[S]:
    """No sample yet, for a 2-D (range, bearing) or 3-D (and elevation) radar."""
    return SensorState(calibration=config.calibrator.init((*batch_shape, channels)))


@dataclass(frozen=True, slots=True)
class Scan:
    """The plots of one scan of one sensor, other than the reference's: z, sigma (*B, N, 2)."""

    t_s: float
    z: Array
    sigma: Array


@dataclass(frozen=True, slots=True)
class Correction:
    """Corrected plots (*B, N, 2) and what was subtracted; rho is NaN where no ρ was used."""

    z: Array
    variance: Array
    systematic: Array
    random: Array
    rho: Array
    status: Status
    reason: str | None
    time_offset_s: Array | float = 0.0  # the radar clock's offset: subtract it from the stamps


@dataclass(frozen=True, slots=True)
class RandomTransfer:
    """A scan's references, once used: the stacked `reference` (*B, M, ...), ε₁ⁱ (6) and var vᵢ
    (*B, M, n), Σ_v (*B, n, M, M) (`reference_covariance`), and the update's P⁻ (*B, n) and
    weights aᵢ (*B, M, n) (`calibration.Calibrator.update_many`)."""

    reference: Reference
    eps1: Array
    var_v: Array
    covariance: Array
    prior_var: Array
    weight: Array


@dataclass(frozen=True, slots=True)
class ScanCalibration(Generic[S]):
    """What one scan gives every plot of that scan: the calibration after the scan's update, δ̄₁
    at each reference and its variance (*B, M, n), and the random transfer when the scan had
    references (status `corrected`)."""

    status: Status
    reason: str | None
    calibration: S
    estimate: Array | None = None
    estimate_var: Array | None = None
    random: RandomTransfer | None = None


def calibrate(
    state: SensorState[S],
    references: Reference | None,
    t_s: float,
    config: TransferConfig[S],
    missing_reason: str = "no reference plot in this scan",
    error: tuple[Array, Array] | None = None,
) -> tuple[SensorState[S], ScanCalibration[S]]:
    """The paper's steps 2-4 for one scan with M references (*B, M, ...; `stack_references`):
    δ₁ⁱ (4), the D update with all of them (5, `Calibrator.update_many`), ε₁ⁱ (6). `error`:
    δ₁ⁱ and var vᵢ (*B, M, n) when the caller has them already (`reference_error`)."""
    cal = config.calibrator
    if references is None:
        if cal.count(state.calibration) == 0:
            reason = f"not calibrated yet; {missing_reason}"
            return state, ScanCalibration(Status.UNCORRECTED, reason, state.calibration)
        return state, ScanCalibration(Status.BIAS_ONLY, missing_reason, state.calibration)

    if state.last_update_s is not None and t_s < state.last_update_s:
        raise ValueError(f"scan at t={t_s} s is before the last update at {state.last_update_s} s")
    dt = 0.0 if state.last_update_s is None else t_s - state.last_update_s
    delta, var_v = reference_error(references) if error is None else error
    cov = reference_covariance(config, references, var_v)
    geometry = Geometry(references.z, references.rate)
    calibration, prior = cal.update_many(state.calibration, delta, cov, dt, geometry)
    estimate, estimate_var = at_reference(config, calibration, references.z, references.rate)
    random = RandomTransfer(
        reference=references,
        eps1=tr.separate(delta, estimate),
        var_v=var_v,
        covariance=cov,
        prior_var=prior.variance,
        weight=prior.weight,
    )
    scan_cal = ScanCalibration(Status.CORRECTED, None, calibration, estimate, estimate_var, random)
    return SensorState(calibration=calibration, last_update_s=t_s), scan_cal


def apply(
    scan_cal: ScanCalibration[S], z: Array, sigma: Array, config: TransferConfig[S]
) -> Correction:
    """The paper's steps 5-7 for plots z, sigma (*B, N, n) of a calibrated scan: (7), (11), (13).

    The random error is predicted from all M references (`transfer`): `gain = mmse` by the
    best linear unbiased predictor (kriging, ρ between every pair), `gain = paper` by the paper's
    G = √ρ·C from the nearest reference alone; `rho` in the result is the ρ to the nearest.

    With a declared bias vector, δ̄₂ = C₂·b at each plot's geometry, and the random transfer is
    the paper's with the transfer's C = diag(c); the corrected variance adds what C₂ ≠ C₁ adds to
    the calibration error, diag(C₂PC₂ᵀ) - diag(C₁PC₁ᵀ) with C₁ the nearest reference's (0 for the
    offsets, first order otherwise).
    """
    var2 = np.square(sigma)
    zeros = np.zeros_like(z)
    no_rho = np.full_like(z, np.nan)
    rt = scan_cal.random
    tau = config.calibrator.time_offset_s(scan_cal.calibration)
    if scan_cal.status is Status.UNCORRECTED:
        return Correction(z, var2, zeros, zeros, no_rho, scan_cal.status, scan_cal.reason, tau)
    systematic, systematic_var = systematic_at(config, scan_cal.calibration, z)
    if rt is None:
        z_hat = tr.correct(z, systematic, zeros)
        return Correction(
            z_hat,
            var2 + systematic_var,
            systematic,
            zeros,
            no_rho,
            scan_cal.status,
            scan_cal.reason,
            tau,
        )

    d = distance_m(plot_to_cartesian(z), rt.reference)
    nearest = _one_hot(np.argmin(d, axis=-1), d.shape[-1])
    rho = config.rho_at(d, z.shape[-1])
    rho_nearest = _at_nearest(rho, nearest)
    kappa = tr.correlation_coefficient(rho, config.correlation)
    cross = np.swapaxes(
        kappa * rt.reference.sigma[..., None, :, :] * sigma[..., :, None, :], -1, -2
    )
    random, var, _ = _kriged(rt, config, cross, var2, rho_nearest, nearest, None)
    assert scan_cal.estimate_var is not None
    c = per_channel(config.c, z.shape[-1])
    at_ref = _at_nearest(c**2 * scan_cal.estimate_var[..., None, :, :], nearest)
    var = var + np.maximum(systematic_var - at_ref, 0.0)
    z_hat = tr.correct(z, systematic, random)
    return Correction(z_hat, var, systematic, random, rho_nearest, Status.CORRECTED, None, tau)


@dataclass(frozen=True, slots=True)
class LeaveOneOut:
    """Each reference i of a scan corrected from the others (*B, M, n): its corrected plot `z`
    and `variance`, its `residual` against its own GPS (wrapped) and that residual's variance,
    and `nees` (*B, M), Σ over the n channels of residual² / residual_variance (χ², n dof)."""

    z: Array
    variance: Array
    residual: Array
    residual_variance: Array
    nees: Array


def leave_one_out(scan_cal: ScanCalibration[S], config: TransferConfig[S]) -> LeaveOneOut | None:
    """Each reference i corrected as a target from the M - 1 others, never from itself (None with
    fewer than two references): a direct sample of the correction's error, without truth.

    The scan's calibration used i, so i's own vᵢ is in δ̄ with weight aᵢ: with Gᵢ = 0 its error
    is E = nᵢ - Σ Tₖ·vₖ - L·u⁻ with Tᵢ = (C - ΣG)·aᵢ (`transfer.optimal_total_gain`'s `exclude`),
    and cov(nᵢ, vₖ) = Σ_v,ik (k ≠ i), σᵢ² (k = i). Its systematic part is C·δ̄ⁱ, the estimate at
    its own geometry (rates included); the bias model's geometry term is taken against the
    nearest other reference, as in `apply`. The residual r = ẑᵢ - polar(GPSᵢ) = E - gᵢ, and
    gᵢ enters E through vᵢ = nᵢ - gᵢ, so var r = var E + var gᵢ·(1 - 2·Tᵢ): the GPS variance
    added, less what the calibration took from it. The paper's gain uses the nearest other."""
    rt = scan_cal.random
    if rt is None or rt.eps1.shape[-2] < 2:
        return None
    assert scan_cal.estimate is not None
    assert scan_cal.estimate_var is not None
    ref = rt.reference
    n, m = ref.z.shape[-1], ref.z.shape[-2]
    c = per_channel(config.c, n)
    own = np.eye(m, dtype=bool)
    d = distance_m(ref.gps_m[..., :n], ref)
    nearest = _one_hot(np.argmin(np.where(own, np.inf, d), axis=-1), m)
    rho_nearest = _at_nearest(config.rho_at(d, n), nearest)
    var_n = np.square(ref.sigma)
    cross = np.swapaxes(rt.covariance, -2, -3).copy()  # (*B, M, n, M): cov(nᵢ, vₖ)
    cross[..., np.arange(m), :, np.arange(m)] = np.moveaxis(var_n, -2, 0)
    random, var, total = _kriged(rt, config, cross, var_n, rho_nearest, nearest, own[:, None, :])
    at_ref = _at_nearest(c**2 * scan_cal.estimate_var[..., None, :, :], nearest)
    var = var + np.maximum(c**2 * scan_cal.estimate_var - at_ref, 0.0)
    z_hat = tr.correct(ref.z, c * scan_cal.estimate, random)
    residual = tr.wrap_channels(z_hat - cartesian_to_polar(ref.gps_m)[..., :n])
    own_total = np.diagonal(total, axis1=-3, axis2=-1)  # (*B, n, M): Tᵢ of target i
    residual_var = var + (rt.var_v - var_n) * (1.0 - 2.0 * np.swapaxes(own_total, -1, -2))
    nees = np.sum(np.square(residual) / residual_var, axis=-1)
    return LeaveOneOut(z_hat, var, residual, residual_var, nees)


def _one_hot(index: NDArray[np.intp], m: int) -> NDArray[np.bool_]:
    """(*B, N, M), true at each plot's reference `index` (*B, N)."""
    return np.asarray(np.arange(m) == index[..., None])


def _at_nearest(x: Array, nearest: NDArray[np.bool_]) -> Array:
    """x (*B, N, M, n) at each plot's nearest reference, `nearest` one-hot (*B, N, M): a sum of
    that one term and zeros, (*B, N, n), exactly the value."""
    return np.asarray(np.where(nearest[..., None], x, 0.0).sum(axis=-2))


def _kriged(
    rt: RandomTransfer,
    config: TransferConfig[S],
    cross: Array,
    var_target: Array,
    rho_nearest: Array,
    nearest: NDArray[np.bool_],
    exclude: Array | None,
) -> tuple[Array, Array, Array]:
    """The random transfer to targets of noise variance `var_target` (*B, N, n) and covariance
    `cross` (*B, N, n, M) with the references' vᵢ: ε₂ = Σ Gᵢ·ε₁ⁱ and var E (*B, N, n), and the
    total gains T (*B, N, n, M) (`transfer`). The paper's gain is √ρ·C on the `nearest`
    reference (one-hot (*B, N, M)), `rho_nearest` (*B, N, n) the ρ to it; the kriging's leaves
    out the reference `exclude` (one-hot (N, 1, M)) names."""
    n = var_target.shape[-1]
    c = per_channel(config.c, n)
    cov = rt.covariance[..., None, :, :, :]
    p_prior = rt.prior_var[..., None, :]
    a = np.swapaxes(rt.weight, -1, -2)[..., None, :, :]
    if config.gain is tr.Gain.PAPER:
        gain = tr.paper_gain(rho_nearest, c)[..., None] * nearest[..., None, :]
    else:
        gain = tr.mmse_gain(cov, cross, c, p_prior, a, exclude)
    total, lag = tr.total_gain(gain, c, a)
    random = tr.transfer_random(gain, np.swapaxes(rt.eps1, -1, -2)[..., None, :, :])
    return random, tr.corrected_variance(var_target, cross, cov, total, lag, p_prior), total


def step(
    state: SensorState[S],
    scan: Scan,
    references: Reference | None,
    config: TransferConfig[S],
    missing_reason: str = "no reference plot in this scan",
) -> tuple[SensorState[S], Correction]:
    """One scan: update the calibration from its references (*B, M, ...; if any) and correct the
    other plots.

    `calibrate` then `apply`; the streaming service calls the two halves, so that plots that
    arrive after their scan's reference are corrected at once, with the same numbers.
    """
    state, scan_cal = calibrate(state, references, scan.t_s, config, missing_reason)
    return state, apply(scan_cal, scan.z, scan.sigma, config)
