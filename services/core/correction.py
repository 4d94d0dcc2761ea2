"""The per-scan step: state + one scan's plots + the reference -> new state + corrected plots.

`step` is the one function that both the offline experiment (batched over Monte-Carlo runs) and the
streaming correction service (one sensor, one scan) call. Arrays may carry any leading batch shape
B: the reference is (*B, n), the scan's plots (*B, N, n), with n = 2 channels (range, bearing)
or 3 (and elevation, for a 3-D radar).

At each scan with a reference (the paper's steps 2-7; `calibrate` does 2-4, `apply` 5-7):
  δ₁ from eq. (4) -> D update, eq. (5) -> ε₁, eq. (6) -> δ̄₂ = C·δ̄₁, eq. (7)
  -> ε₂ = G·ε₁, eq. (11) -> ẑ₂ = z₂ - δ̄₂ - ε₂, eq. (13), with var E from `transfer`.
Without a reference: `bias_only`, ẑ₂ = z₂ - C·δ̄₁ with var σ₂² + C²·var δ̄₁; before any
calibration: `uncorrected`, ẑ₂ = z₂ with var σ₂².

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
from errxfer.services.core.geometry import per_channel, plot_to_cartesian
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
        if self.alpha_per_m is not None and min(self.alpha_per_m) < 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha_per_m}")

    def rho_for(self, z: Array, reference: Reference) -> Array:
        """ρ per plot and channel (*B, N, 2): fixed, or eq. (1) with d from the measurements."""
        n = z.shape[-1]
        if self.rho is not None:
            return np.broadcast_to(per_channel(self.rho, n), z.shape).copy()
        assert self.alpha_per_m is not None
        d = np.linalg.norm(plot_to_cartesian(z) - reference.gps_m[..., None, :n], axis=-1)
        return tr.correlation_from_distance(d, per_channel(self.alpha_per_m, n))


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
    """A scan's reference, once used: ε₁ (6), var v, and the D update's P⁻ and weight a (*B, 2)."""

    reference: Reference
    eps1: Array
    var_v: Array
    prior_var: Array
    weight: Array


@dataclass(frozen=True, slots=True)
class ScanCalibration(Generic[S]):
    """What one scan gives every plot of that scan: the calibration after the scan's update, δ̄₁
    at the reference and its variance (*B, 2), and the random transfer when the scan had a
    reference (status `corrected`)."""

    status: Status
    reason: str | None
    calibration: S
    estimate: Array | None = None
    estimate_var: Array | None = None
    random: RandomTransfer | None = None


def calibrate(
    state: SensorState[S],
    reference: Reference | None,
    t_s: float,
    config: TransferConfig[S],
    missing_reason: str = "no reference plot in this scan",
) -> tuple[SensorState[S], ScanCalibration[S]]:
    """The paper's steps 2-4 for one scan: δ₁ (4), the D update (5), ε₁ (6)."""
    cal = config.calibrator
    if reference is None:
        if cal.count(state.calibration) == 0:
            reason = f"not calibrated yet; {missing_reason}"
            return state, ScanCalibration(Status.UNCORRECTED, reason, state.calibration)
        return state, ScanCalibration(Status.BIAS_ONLY, missing_reason, state.calibration)

    if state.last_update_s is not None and t_s < state.last_update_s:
        raise ValueError(f"scan at t={t_s} s is before the last update at {state.last_update_s} s")
    dt = 0.0 if state.last_update_s is None else t_s - state.last_update_s
    delta, var_v = reference_error(reference)
    geometry = Geometry(reference.z, reference.rate)
    calibration, prior = cal.update(state.calibration, delta, var_v, dt, geometry)
    estimate, estimate_var = at_reference(config, calibration, reference.z, reference.rate)
    random = RandomTransfer(
        reference=reference,
        eps1=tr.separate(delta, estimate),
        var_v=var_v,
        prior_var=prior.variance,
        weight=prior.weight,
    )
    scan_cal = ScanCalibration(Status.CORRECTED, None, calibration, estimate, estimate_var, random)
    return SensorState(calibration=calibration, last_update_s=t_s), scan_cal


def apply(
    scan_cal: ScanCalibration[S], z: Array, sigma: Array, config: TransferConfig[S]
) -> Correction:
    """The paper's steps 5-7 for plots z, sigma (*B, N, 2) of a calibrated scan: (7), (11), (13).

    With a declared bias vector, δ̄₂ = C₂·b at each plot's geometry, and the random transfer is
    the paper's with the transfer's C = diag(c); the corrected variance adds what C₂ ≠ C₁ adds to
    the calibration error, diag(C₂PC₂ᵀ) - diag(C₁PC₁ᵀ) (0 for the offsets, first order otherwise).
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

    c = per_channel(config.c, z.shape[-1])
    rho = config.rho_for(z, rt.reference)
    kappa = tr.correlation_coefficient(rho, config.correlation)
    cross = kappa * rt.reference.sigma[..., None, :] * sigma
    var_v = rt.var_v[..., None, :]
    p_prior = rt.prior_var[..., None, :]
    a = rt.weight[..., None, :]
    if config.gain is tr.Gain.PAPER:
        gain = tr.paper_gain(rho, c)
    else:
        gain = tr.mmse_gain(cross, var_v, c, p_prior, a)
    random = tr.transfer_random(gain, rt.eps1[..., None, :])
    total = tr.total_gain(gain, c, a)
    var = tr.corrected_variance(var2, cross, var_v, total, c, p_prior)
    assert scan_cal.estimate_var is not None
    var = var + np.maximum(systematic_var - c**2 * scan_cal.estimate_var[..., None, :], 0.0)
    z_hat = tr.correct(z, systematic, random)
    return Correction(z_hat, var, systematic, random, rho, Status.CORRECTED, None, tau)


def step(
    state: SensorState[S],
    scan: Scan,
    reference: Reference | None,
    config: TransferConfig[S],
    missing_reason: str = "no reference plot in this scan",
) -> tuple[SensorState[S], Correction]:
    """One scan: update the calibration from the reference (if any) and correct the other plots.

    `calibrate` then `apply`; the streaming service calls the two halves, so that plots that
    arrive after their scan's reference are corrected at once, with the same numbers.
    """
    state, scan_cal = calibrate(state, reference, scan.t_s, config, missing_reason)
    return state, apply(scan_cal, scan.z, scan.sigma, config)
