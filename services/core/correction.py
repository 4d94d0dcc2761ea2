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
calibration: `uncorrected`, ẑ₂ = z₂ with var σ₂². What every plot of a scan takes from it
whatever the plot (δ̄₂ where the calibrator's C is I, and the gains that a fixed ρ makes those of
each plot's nearest reference) is made once, when the scan is calibrated (`prepare`), so that
`apply` does per plot only what the plot changes. With two references or more,
`leave_one_out` corrects each from the others: a sample of the correction's error, truth-free.

The calibrator is any `calibration.Calibrator[S]`: one of the paper's per-channel operators D, or
a declared bias vector (`biasmodel.BiasModel`), whose own C is the Jacobian at each plot's
geometry rather than I. Each is given the reference's geometry when it updates and the plots'
geometry when it is read (`at`), and takes from it what it needs; the transfer's C = diag(c) of
eqs. (7)-(9) is applied on top, to the systematic part (`systematic_at`) and in the random gain.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cache
from typing import Any, Generic, NamedTuple, TypeVar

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
    _channels: dict[int, Channels] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if (self.rho is None) == (self.alpha_per_m is None):
            raise ValueError("give exactly one of rho and alpha_per_m")
        if self.rho is not None and not all(0.0 <= r <= 1.0 for r in self.rho):
            raise ValueError(f"rho must be in [0, 1], got {self.rho}")
        if self.alpha_per_m is not None and not all(
            np.isfinite(a) and a >= 0 for a in self.alpha_per_m
        ):
            raise ValueError(f"alpha must be finite and >= 0, got {self.alpha_per_m}")
        object.__setattr__(self, "_channels", {n: Channels.of(self, n) for n in (2, 3)})

    def channels(self, n: int) -> Channels:
        """The per-channel constants for n = 2 or 3 channels (made once, with the config)."""
        return self._channels[n]

    def rho_at(self, d: Array | None, n: int) -> Array:
        """ρ at distances d (...), broadcasting to (..., n): a fixed ρ per channel (n,) whatever
        d (which may then be None), or eq. (1), ρ = exp(-α·d) (..., n)."""
        ch = self._channels[n]
        if ch.rho is not None:
            return ch.rho
        assert ch.alpha is not None
        assert d is not None
        return tr.correlation_from_distance(d, ch.alpha)

    def kappa_at(self, d: Array | None, n: int) -> tuple[Array, Array]:
        """ρ (`rho_at`) and κ (`transfer.correlation_coefficient`) at distances d (...), each
        broadcasting to (..., n); a fixed ρ's κ is taken once, with the config."""
        ch = self._channels[n]
        rho = self.rho_at(d, n)
        if ch.kappa is not None:
            return rho, ch.kappa
        return rho, tr.correlation_coefficient(rho, self.correlation)


@dataclass(frozen=True, slots=True)
class Channels:
    """A transfer's constants per channel (n,): C = diag(c) and c², the fixed ρ, its κ and the
    paper's gain √ρ·C (eqs. (11)-(12)), or eq. (1)'s α (`per_channel`: a 3-D radar's elevation
    takes the bearing's values)."""

    c: Array
    c2: Array
    rho: Array | None
    kappa: Array | None
    gain: Array | None
    alpha: Array | None

    @staticmethod
    def of(config: TransferConfig[S], n: int) -> Channels:
        c = per_channel(config.c, n)
        rho = None if config.rho is None else per_channel(config.rho, n)
        kappa = None if rho is None else tr.correlation_coefficient(rho, config.correlation)
        gain = None if rho is None else tr.paper_gain(rho, c)
        alpha = None if config.alpha_per_m is None else per_channel(config.alpha_per_m, n)
        return Channels(c, c**2, rho, kappa, gain, alpha)


def distance_m(points_m: Array, reference: Reference) -> Array:
    """Distances (*B, N, M) from points (*B, N, n) (Cartesian, m) to the references' GPS
    positions (*B, M, m), over the points' n axes (a 2-D radar's: horizontal)."""
    n = points_m.shape[-1]
    gps = reference.gps_m[..., :n]
    return np.asarray(np.linalg.norm(points_m[..., :, None, :] - gps[..., None, :, :], axis=-1))


def reference_covariance(config: TransferConfig[S], reference: Reference, var_v: Array) -> Array:
    """Σ_v (*B, n, M, M) of the references' vᵢ = nᵢ - gᵢ per channel: var vᵢ (*B, M, n) on the
    diagonal, κ(ρ(dᵢⱼ))·σᵢ·σⱼ off it, dᵢⱼ between their GPS positions (GPS errors independent;
    a fixed ρ needs no distance; one reference: its var v₁ alone)."""
    n, m = reference.z.shape[-1], var_v.shape[-2]
    var = var_v.swapaxes(-1, -2)  # (*B, n, M)
    if m == 1:
        return var[..., None]
    ch = config.channels(n)
    if ch.kappa is None:
        _, kappa = config.kappa_at(distance_m(reference.gps_m[..., :n], reference), n)
        kappa = np.moveaxis(kappa, -1, -3)  # (*B, n, M, M)
    else:
        kappa = ch.kappa[:, None, None]
    sigma = reference.sigma.swapaxes(-1, -2)  # (*B, n, M)
    cov = kappa * sigma[..., :, None] * sigma[..., None, :]
    diagonal = np.arange(m)
    cov[..., diagonal, diagonal] = var
    return cov


def systematic_at(config: TransferConfig[S], calibration: S, z: Array) -> tuple[Array, Array]:
    """δ̄₂ = C·δ̄₁, eqs. (7)-(9), the systematic error the calibration gives plots z (..., n), and
    its variance C²·var δ̄₁, with C = diag(c) on the calibrator's own δ̄₁ at the plots' geometry
    (the paper's offsets: the same for every plot; a declared bias vector: C₁·b with C₁ its
    Jacobian at each plot; a target's time offset is removed from its stamp instead)."""
    own, var = config.calibrator.at(calibration, Geometry(z))
    ch = config.channels(np.shape(z)[-1])
    return tr.transfer_systematic(ch.c, own), ch.c2 * var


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


class Correction(NamedTuple):
    """Corrected plots (*B, N, 2) and what was subtracted; rho is NaN where no ρ was used;
    `nearest` (*B, N) each plot's nearest reference (its index on the scan's reference axis),
    where the scan had references."""

    z: Array
    variance: Array
    systematic: Array
    random: Array
    rho: Array
    status: Status
    reason: str | None
    time_offset_s: Array | float = 0.0  # the radar clock's offset: subtract it from the stamps
    nearest: NDArray[np.intp] | None = None


class RandomTransfer(NamedTuple):
    """A scan's references, once used: the stacked `reference` (*B, M, ...), ε₁ⁱ (6) and var vᵢ
    (*B, M, n), Σ_v (*B, n, M, M) (`reference_covariance`), and the update's P⁻ (*B, n) and
    weights aᵢ (*B, M, n) (`calibration.Calibrator.update_many`)."""

    reference: Reference
    eps1: Array
    var_v: Array
    covariance: Array
    prior_var: Array
    weight: Array


class ScanArrays(NamedTuple):
    """A calibrated scan's arrays that its plots' random transfer takes (`_transferred`), each
    with the scan's batch shape *B first, None where the transfer has no use for it: the
    references' GPS (*B, M, m), for each plot's nearest; C²·var δ̄₁ at them (*B, M, n), for the
    geometry term where the calibrator's own C is not I (`Calibrator.uniform`). With gains of
    each plot's own (the kriging's, or ρ from each plot's distance): the references' sigmas and
    ε₁ⁱ (*B, M, n), Σ_v (*B, n, M, M), P⁻ (*B, n) and the aᵢ (*B, M, n). With gains that are
    those of its nearest reference j alone (the paper's at a fixed ρ, G = √ρ·C on j), per j
    (*B, M, n): ε₂ = Σ Gᵢ·ε₁ⁱ (`random`), Σᵢ Tᵢ·κ·σᵢ (`cross`: Σᵢ Tᵢ·cᵢ of a plot of sigma σ₂
    is σ₂ times it) and Tᵀ·Σ_v·T + L²·P⁻ (`variance`), so that the plot's var E is
    σ₂² - 2·σ₂·cross + variance (`transfer.corrected_variance`)."""

    gps_m: Array
    estimate_var: Array | None
    ref_sigma: Array | None = None
    eps1: Array | None = None
    covariance: Array | None = None
    prior_var: Array | None = None
    weight: Array | None = None
    random: Array | None = None
    cross: Array | None = None
    variance: Array | None = None


class Prepared(NamedTuple):
    """What a calibrated scan gives each of its plots whatever the plot, made once when the scan
    is calibrated (`prepare`), for the transfer `config`: δ̄₂ = C·δ̄₁ and its variance C²·var δ̄₁
    (*B, 1, n) where the calibrator's own C is I (`Calibrator.uniform`; else None, each plot's
    own: `systematic_at`), and the random transfer's arrays (None without a reference)."""

    config: TransferConfig[Any]
    systematic: Array | None
    systematic_var: Array | None
    transfer: ScanArrays | None


@dataclass(frozen=True, slots=True)
class ScanCalibration(Generic[S]):
    """What one scan gives every plot of that scan: the calibration after the scan's update, δ̄₁
    at each reference and its variance (*B, M, n), and the random transfer when the scan had
    references (status `corrected`); the radar clock's offset the calibration holds (s, *B);
    what its plots take from it, made once for each transfer it is applied with (`_prepared`)."""

    status: Status
    reason: str | None
    calibration: S
    estimate: Array | None = None
    estimate_var: Array | None = None
    random: RandomTransfer | None = None
    time_offset_s: Array | float = 0.0
    prepared: dict[int, Prepared] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )  # not carried over by `dataclasses.replace`, whose copy may differ


def calibrate(
    state: SensorState[S],
    references: Reference | None,
    t_s: float,
    config: TransferConfig[S],
    missing_reason: str = "no reference plot in this scan",
    error: tuple[Array, Array] | None = None,
) -> tuple[SensorState[S], ScanCalibration[S]]:
    """The paper's steps 2-4 for one scan with M references (*B, M, ...; `stack_references`):
    δ₁ⁱ (4), the D update with all of them (5, `Calibrator.update_many`), ε₁ⁱ (6). `error` is
    δ₁ⁱ and var vᵢ (*B, M, n) of eq. (4) when the caller has them already
    (`reference.reference_error` of these references), so that they are computed once."""
    cal = config.calibrator
    if references is None:
        tau = cal.time_offset_s(state.calibration)
        if cal.count(state.calibration) == 0:
            reason = f"not calibrated yet; {missing_reason}"
            return state, ScanCalibration(
                Status.UNCORRECTED, reason, state.calibration, time_offset_s=tau
            )
        return state, ScanCalibration(
            Status.BIAS_ONLY, missing_reason, state.calibration, time_offset_s=tau
        )

    if state.last_update_s is not None and t_s < state.last_update_s:
        raise ValueError(f"scan at t={t_s} s is before the last update at {state.last_update_s} s")
    dt = 0.0 if state.last_update_s is None else t_s - state.last_update_s
    delta, var_v = reference_error(references) if error is None else error
    cov = reference_covariance(config, references, var_v)
    geometry = Geometry(references.z, references.rate)
    calibration, prior = cal.update_many(state.calibration, delta, cov, dt, geometry)
    estimate, estimate_var = cal.at(calibration, geometry)  # `at_reference`
    random = RandomTransfer(
        reference=references,
        eps1=tr.separate(delta, estimate),
        var_v=var_v,
        covariance=cov,
        prior_var=prior.variance,
        weight=prior.weight,
    )
    scan_cal = ScanCalibration(
        Status.CORRECTED,
        None,
        calibration,
        estimate,
        estimate_var,
        random,
        cal.time_offset_s(calibration),
    )
    return SensorState(calibration=calibration, last_update_s=t_s), scan_cal


def prepare(scan_cal: ScanCalibration[S], config: TransferConfig[S]) -> Prepared:
    """What every plot of a calibrated scan takes from it (`Prepared`), for the transfer
    `config`: the systematic part where it is the same at every plot (`_scan_systematic`), and
    the random transfer's arrays with the gains made once where a fixed ρ makes them those of
    the nearest reference (`_nearest_gains`)."""
    systematic, systematic_var = _scan_systematic(scan_cal, config) or (None, None)
    if scan_cal.random is None:
        return Prepared(config, systematic, systematic_var, None)
    arrays = _nearest_gains(_scan_arrays(scan_cal, config), config)
    return Prepared(config, systematic, systematic_var, arrays)


def _prepared(scan_cal: ScanCalibration[S], config: TransferConfig[S]) -> Prepared:
    """The scan's `Prepared` for the transfer `config`, made at its first use and kept in the
    scan's `prepared` (by the transfer's identity) for the plots that come after."""
    made = scan_cal.prepared.get(id(config))
    if made is None or made.config is not config:
        made = scan_cal.prepared[id(config)] = prepare(scan_cal, config)
    return made


def _scan_systematic(
    scan_cal: ScanCalibration[S], config: TransferConfig[S]
) -> tuple[Array, Array] | None:
    """δ̄₂ = C·δ̄₁ and C²·var δ̄₁ (*B, 1, n), the same at every plot of the scan where the
    calibrator's own C is I (`Calibrator.uniform`, δ̄₁ its `_scan_estimate`); None where each
    plot has its own (`systematic_at`)."""
    cal = config.calibrator
    if not cal.uniform:
        return None
    own, var = _scan_estimate(scan_cal, cal)
    ch = config.channels(own.shape[-1])
    return tr.transfer_systematic(ch.c, own), ch.c2 * var


def _scan_estimate(scan_cal: ScanCalibration[S], cal: Calibrator[S]) -> tuple[Array, Array]:
    """δ̄₁ and var δ̄₁ (*B, 1, n) of a calibrator whose own C is I: at the scan's first
    reference where it has references, else the calibration's estimate."""
    if scan_cal.estimate is None or scan_cal.estimate_var is None:
        own, var = cal.estimate(scan_cal.calibration)
        return own[..., None, :], var[..., None, :]
    return scan_cal.estimate[..., :1, :], scan_cal.estimate_var[..., :1, :]


def _scan_arrays(scan_cal: ScanCalibration[S], config: TransferConfig[S]) -> ScanArrays:
    """A scan's arrays for the random transfer (`ScanArrays`), with gains of each plot's own."""
    rt = scan_cal.random
    assert rt is not None
    assert scan_cal.estimate_var is not None
    c2 = config.channels(rt.eps1.shape[-1]).c2
    est_var = None if config.calibrator.uniform else c2 * scan_cal.estimate_var
    ref = rt.reference
    return ScanArrays(
        ref.gps_m, est_var, ref.sigma, rt.eps1, rt.covariance, rt.prior_var, rt.weight
    )


def _nearest_gains(scan: ScanArrays, config: TransferConfig[S]) -> ScanArrays:
    """`scan` (*B, ...) with the gains that are the nearest reference's alone made once, per
    reference j (`ScanArrays`), where the gain is the paper's at a fixed ρ: `_kriged` of one
    target nearest to each reference j in turn, without noise (σ₂ = 0: var E less σ₂² - 2·Tᵀc,
    terms not computed); else `scan` as it is (the gains are each plot's own)."""
    if scan.eps1 is None or scan.ref_sigma is None:
        return scan
    m, n = scan.eps1.shape[-2:]
    ch = config.channels(n)
    if config.gain is not tr.Gain.PAPER or ch.rho is None or ch.kappa is None:
        return scan
    assert scan.covariance is not None
    assert scan.prior_var is not None
    assert scan.weight is not None
    each = _identity(m)  # target j's nearest reference is j
    arrays = (scan.eps1, scan.covariance, scan.prior_var, scan.weight)
    random, variance, total = _kriged(arrays, config, None, None, None, each, None)
    kappa_sigma = ch.kappa[:, None] * scan.ref_sigma.swapaxes(-1, -2)  # κ·σᵢ (*B, n, M)
    cross = tr.sum_last(total * kappa_sigma[..., None, :, :])
    return ScanArrays(scan.gps_m, scan.estimate_var, random=random, cross=cross, variance=variance)


@cache
def _identity(m: int) -> NDArray[np.bool_]:
    """The one-hot (M, M) of M targets each nearest to its own reference (read-only: shared)."""
    each = np.eye(m, dtype=bool)
    each.flags.writeable = False
    return each


def _systematic(prepared: Prepared, calibration: S, z: Array) -> tuple[Array, Array]:
    """δ̄₂ (*B, N, n) and its variance at plots z (*B, N, n): the scan's own where it is the
    same at every plot (its variance (*B, 1, n) then, which broadcasts so), else each plot's
    (`systematic_at`)."""
    if prepared.systematic is None or prepared.systematic_var is None:
        return systematic_at(prepared.config, calibration, z)
    return _full(prepared.systematic, z.shape), prepared.systematic_var


def _full(x: Array, shape: tuple[int, ...]) -> Array:
    """x broadcast to `shape`, a new array."""
    out = np.empty(shape)
    out[...] = x
    return out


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
    status, reason, tau = scan_cal.status, scan_cal.reason, scan_cal.time_offset_s
    if status is Status.UNCORRECTED:
        zeros = np.zeros_like(z)
        return Correction(z, var2, zeros, zeros, np.full_like(z, np.nan), status, reason, tau)
    prepared = _prepared(scan_cal, config)
    systematic, systematic_var = _systematic(prepared, scan_cal.calibration, z)
    if prepared.transfer is None:
        zeros = np.zeros_like(z)
        z_hat = tr.correct(z, systematic, zeros)
        no_rho = np.full_like(z, np.nan)
        var = var2 + systematic_var
        return Correction(z_hat, var, systematic, zeros, no_rho, status, reason, tau)
    random, var, rho, nearest = _transferred(
        prepared.transfer, z, sigma, var2, systematic_var, config
    )
    z_hat = tr.correct(z, systematic, random)
    return Correction(z_hat, var, systematic, random, rho, status, None, tau, nearest)


def apply_scans(
    scan_cals: Sequence[ScanCalibration[S]],
    z: Array,
    sigma: Array,
    counts: Sequence[int],
    config: TransferConfig[S],
) -> list[Correction]:
    """`apply` to the plots of K scans of one sensor at once (unbatched: no leading B), each
    plot with its own scan's calibration: z, sigma (N, n) the scans' plots, scan k's `counts[k]`
    rows after scan k - 1's; one `Correction` per scan, its rows of the one computation.

    The scans are calibrated in order, each from the last (`calibrate`); their corrections are
    independent given the calibrations, so scan k's arrays (`ScanArrays`, made when it was
    calibrated: `prepare`) are stacked on a leading axis and taken at each plot (a batch axis
    B = N of one plot each), and eqs. (7), (11), (13) run once for all of them (the systematic
    part δ̄₂ = C·δ̄₁ at each plot per scan: the scan's own, or its calibrator's `at`). Scans with
    M references each go together; without a random transfer, the systematic part alone
    (`bias_only`), or nothing (`uncorrected`). The numbers are `apply`'s, scan by scan."""
    if len(counts) != len(scan_cals) or sum(counts) != len(z):
        raise ValueError(f"{len(z)} plots for scans of {list(counts)} plots")
    if len(scan_cals) == 1:
        return [apply(scan_cals[0], z, sigma, config)]
    k_scans = len(scan_cals)
    edges = np.cumsum([0, *counts]).tolist()
    spans = [slice(edges[k], edges[k + 1]) for k in range(k_scans)]
    which = np.repeat(np.arange(k_scans), counts)  # each plot's scan
    var2 = np.square(sigma)
    systematic, systematic_var = _systematic_of_scans(scan_cals, config, z, which, spans)
    random, var, rho = np.zeros_like(z), var2 + systematic_var, np.full_like(z, np.nan)
    nearest = np.zeros(len(z), dtype=np.intp)
    groups: dict[int, list[int]] = {}  # the scans with a random transfer, by their M
    for k, sc in enumerate(scan_cals):
        if sc.random is not None and counts[k]:
            groups.setdefault(sc.random.eps1.shape[-2], []).append(k)
    for scans in groups.values():
        at: slice | NDArray[np.intp]
        if len(scans) == k_scans:  # all of them: every plot, in order
            at, of_group = slice(None), which
        else:
            position = np.full(k_scans, -1)
            position[scans] = np.arange(len(scans))
            at = np.flatnonzero(position[which] >= 0)
            of_group = position[which[at]]
        at_plot = _at_plots([_scan_arrays(scan_cals[k], config) for k in scans], of_group, config)
        r, v, p, i = _transferred(
            at_plot,
            z[at, None, :],
            sigma[at, None, :],
            var2[at, None, :],
            systematic_var[at, None, :],
            config,
        )
        random[at], var[at], rho[at], nearest[at] = r[:, 0], v[:, 0], p[:, 0], i[:, 0]
    z_hat = tr.correct(z, systematic, random)
    out = []
    for sc, rows in zip(scan_cals, spans, strict=True):
        status, reason, tau = sc.status, sc.reason, sc.time_offset_s
        if status is Status.UNCORRECTED:
            zeros, no_rho = random[rows], rho[rows]
            out.append(Correction(z[rows], var2[rows], zeros, zeros, no_rho, status, reason, tau))
            continue
        near = None if sc.random is None else nearest[rows]
        parts = (z_hat[rows], var[rows], systematic[rows], random[rows], rho[rows])
        out.append(Correction(*parts, status, reason, tau, near))
    return out


def _systematic_of_scans(
    scan_cals: Sequence[ScanCalibration[S]],
    config: TransferConfig[S],
    z: Array,
    which: NDArray[np.intp],
    spans: list[slice],
) -> tuple[Array, Array]:
    """δ̄₂ and C²·var δ̄₁ (N, n) at plots z of K scans (unbatched), each plot of scan `which`
    (N,), rows `spans[k]` of scan k: 0 for a scan not calibrated yet. Where the calibrator's
    own C is I, the scans' δ̄₁ (`_scan_estimate`) stacked (K, n) and taken at each plot; else
    each scan's plots' own (`systematic_at`)."""
    cal = config.calibrator
    ch = config.channels(z.shape[-1])
    if cal.uniform:
        none = np.zeros((1, z.shape[-1]))
        own = [
            (none, none) if sc.status is Status.UNCORRECTED else _scan_estimate(sc, cal)
            for sc in scan_cals
        ]
        est = np.concatenate([e for e, _ in own])
        est_var = np.concatenate([v for _, v in own])
        return tr.transfer_systematic(ch.c, est)[which], (ch.c2 * est_var)[which]
    systematic, systematic_var = np.zeros_like(z), np.zeros_like(z)
    for sc, rows in zip(scan_cals, spans, strict=True):
        if sc.status is not Status.UNCORRECTED and rows.stop > rows.start:
            systematic[rows], systematic_var[rows] = systematic_at(config, sc.calibration, z[rows])
    return systematic, systematic_var


def _at_plots(
    scans: Sequence[ScanArrays], which: NDArray[np.intp], config: TransferConfig[S]
) -> ScanArrays:
    """The arrays of K scans (unbatched) stacked on a leading axis, their nearest reference's
    gains made for all of them at once (`_nearest_gains`), and taken at each plot, of scan
    `which` (N,): a batch axis B = N."""
    columns = zip(*scans, strict=True)
    stack = ScanArrays._make(None if c[0] is None else np.stack(c) for c in columns)
    gains = _nearest_gains(stack, config)
    return ScanArrays._make(None if x is None else x[which] for x in gains)


def _transferred(
    scan: ScanArrays,
    z: Array,
    sigma: Array,
    var2: Array,
    systematic_var: Array,
    config: TransferConfig[S],
) -> tuple[Array, Array, Array, NDArray[np.intp]]:
    """The random transfer to plots z, sigma (*B, N, n) of a scan whose arrays are `scan`
    (`ScanArrays`): ε₂ (*B, N, n), var E with the systematic part's geometry term (`apply`), ρ
    to each plot's nearest reference, and its index (*B, N). The nearest is by distance, but
    where there is one reference and a fixed ρ (no distance needed)."""
    n, m = z.shape[-1], scan.gps_m.shape[-2]
    ch = config.channels(n)
    d = None
    if m == 1 and ch.rho is not None:
        index = np.zeros(z.shape[:-1], dtype=np.intp)
    else:
        points = plot_to_cartesian(z)
        d = np.linalg.norm(points[..., :, None, :] - scan.gps_m[..., None, :, :n], axis=-1)
        index = np.argmin(d, axis=-1)
    if scan.random is not None and scan.cross is not None and scan.variance is not None:
        random = _take(scan.random, index)  # the nearest reference's gains alone: `prepare`
        cross, variance = _take(scan.cross, index, False), _take(scan.variance, index, False)
        var = var2 - 2.0 * sigma * cross + variance
        rho_nearest = _full(config.rho_at(None, n), z.shape)
    else:
        assert scan.ref_sigma is not None
        assert scan.eps1 is not None
        assert scan.covariance is not None
        assert scan.prior_var is not None
        assert scan.weight is not None
        nearest = _one_hot(index, m)
        rho, kappa = config.kappa_at(d, n)
        rho_nearest = _at_nearest(rho, nearest)
        cross = np.swapaxes(
            kappa * scan.ref_sigma[..., None, :, :] * sigma[..., :, None, :], -1, -2
        )
        arrays = (scan.eps1, scan.covariance, scan.prior_var, scan.weight)
        random, var, _ = _kriged(arrays, config, cross, var2, rho_nearest, nearest, None)
    if scan.estimate_var is not None:
        var = var + np.maximum(systematic_var - _take(scan.estimate_var, index), 0.0)
    return random, var, rho_nearest, index


def _take(x: Array, index: NDArray[np.intp], full: bool = True) -> Array:
    """x (*B, M, n) at each plot's reference `index` (*B, N): (*B, N, n), a new array; with one
    reference and not `full`, x itself (*B, 1, n), which broadcasts so (for arithmetic)."""
    if x.shape[-2] == 1:
        return _full(x, (*index.shape, x.shape[-1])) if full else x
    return np.asarray(np.take_along_axis(x, index[..., None], axis=-2))


@dataclass(frozen=True, slots=True)
class LeaveOneOut:
    """Each reference i of a scan corrected from the others (*B, M, n): its corrected plot `z`
    and `variance`, its `residual` against its own GPS (wrapped) and that residual's variance,
    and `nees` (*B, M), Σ over the n channels of residual² / residual_variance (χ², n dof);
    `nearest` (*B, M) its nearest other reference (index) and `rho` (*B, M, n) the ρ to it."""

    z: Array
    variance: Array
    residual: Array
    residual_variance: Array
    nees: Array
    nearest: NDArray[np.intp]
    rho: Array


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
    ch = config.channels(n)
    own = np.eye(m, dtype=bool)
    d = distance_m(ref.gps_m[..., :n], ref)
    index = np.argmin(np.where(own, np.inf, d), axis=-1)
    nearest = _one_hot(index, m)
    rho, _ = config.kappa_at(d, n)
    rho_nearest = _at_nearest(rho, nearest)
    var_n = np.square(ref.sigma)
    cross = np.swapaxes(rt.covariance, -2, -3).copy()  # (*B, M, n, M): cov(nᵢ, vₖ)
    cross[..., np.arange(m), :, np.arange(m)] = np.moveaxis(var_n, -2, 0)
    scan = (rt.eps1, rt.covariance, rt.prior_var, rt.weight)
    random, var, total = _kriged(scan, config, cross, var_n, rho_nearest, nearest, own[:, None, :])
    est_var = ch.c2 * scan_cal.estimate_var
    var = var + np.maximum(est_var - _at_nearest(est_var[..., None, :, :], nearest), 0.0)
    z_hat = tr.correct(ref.z, ch.c * scan_cal.estimate, random)
    residual = tr.wrap_channels(z_hat - cartesian_to_polar(ref.gps_m)[..., :n])
    own_total = np.diagonal(total, axis1=-3, axis2=-1)  # (*B, n, M): Tᵢ of target i
    residual_var = var + (rt.var_v - var_n) * (1.0 - 2.0 * np.swapaxes(own_total, -1, -2))
    nees = np.sum(np.square(residual) / residual_var, axis=-1)
    return LeaveOneOut(z_hat, var, residual, residual_var, nees, index, rho_nearest)


def _one_hot(index: NDArray[np.intp], m: int) -> NDArray[np.bool_]:
    """(*B, N, M), true at each plot's reference `index` (*B, N)."""
    return np.asarray(np.arange(m) == index[..., None])


def _at_nearest(x: Array, nearest: NDArray[np.bool_]) -> Array:
    """x (*B, N, M, n) at each plot's nearest reference, `nearest` one-hot (*B, N, M): a sum of
    that one term and zeros, (*B, N, n), exactly the value."""
    return np.asarray(np.where(nearest[..., None], x, 0.0).sum(axis=-2))


def _kriged(
    scan: tuple[Array, Array, Array, Array],
    config: TransferConfig[S],
    cross: Array | None,
    var_target: Array | None,
    rho_nearest: Array | None,
    nearest: NDArray[np.bool_],
    exclude: Array | None,
) -> tuple[Array, Array, Array]:
    """The random transfer to targets of noise variance `var_target` (*B, N, n) and covariance
    `cross` (*B, N, n, M) with the references' vᵢ, from a scan's ε₁ⁱ (*B, M, n), Σ_v (*B, n, M,
    M), P⁻ (*B, n) and aᵢ (*B, M, n) (`scan`): ε₂ = Σ Gᵢ·ε₁ⁱ and var E (*B, N, n), and the
    total gains T (*B, N, n, M) (`transfer`). The paper's gain is √ρ·C on the `nearest`
    reference (one-hot (*B, N, M)), `rho_nearest` (*B, N, n) the ρ to it (None: the transfer's
    fixed ρ, whose gain is made once, `Channels.gain`); the kriging's leaves out the reference
    `exclude` (one-hot (N, 1, M)) names. `cross` and `var_target` None: targets without noise
    (zero variance and covariance: var E without their terms, `transfer.corrected_variance`)."""
    eps1, covariance, prior_var, weight = scan
    ch = config.channels(eps1.shape[-1])
    c = ch.c
    cov = covariance[..., None, :, :, :]
    p_prior = prior_var[..., None, :]
    a = weight.swapaxes(-1, -2)[..., None, :, :]
    if config.gain is tr.Gain.PAPER:
        paper = ch.gain if rho_nearest is None else tr.paper_gain(rho_nearest, c)
        assert paper is not None
        gain = paper[..., None] * nearest[..., None, :]
    else:
        assert cross is not None
        gain = tr.mmse_gain(cov, cross, c, p_prior, a, exclude)
    total, lag = tr.total_gain(gain, c, a)
    random = tr.transfer_random(gain, eps1.swapaxes(-1, -2)[..., None, :, :])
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
