"""The correction's accuracy measured live, without truth: leave-one-out residuals, their RMSE,
the NEES with its 95 % band, and a quality alarm.

In a scan with M >= 2 references, each reference i is also corrected from the others
(`leave_one_out`): its residual eᵢ = ẑᵢ - polar(GPSᵢ) (n channels) is a direct sample of the
correction's error, and its residual variance Sᵢ = var ẑᵢ + the GPS variance in the channel is
what the correction's covariance says that error should be. The monitor keeps the residuals of
the last `window_scans` scans with one (K samples in all, K = Σ Mₖ) and gives

    RMSE_c   = √(Σ e_c² / K)                     per channel c (m, rad[, rad])
    RMSE_pos = √(Σ (e_r² + (r·e_θ)² [+ (r·e_φ)²]) / K)   in position, m, r the plot's range
    NEES     = (1/K) Σᵢ Σ_c e_c² / S_c                   the mean normalised error, dof n each

If the model (ρ, α, σ) is right, K·NEES is chi-square with n·K degrees of freedom (samples taken
independent), so NEES lies in the two-sided band

    [χ²_{n·K}((1 - p)/2) / K,  χ²_{n·K}((1 + p)/2) / K]   (p = 0.95)

with probability p. NEES above the band: the errors are larger than the covariance says, the
model is too optimistic (ρ too high, α too low, σ too small); below: too pessimistic. The alarm
is raised when NEES stays on one side of its band for `alarm_s` (of the scans' own clock), and
cleared when it comes back into the band.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy.stats import beta, chi2

from errxfer.services.core.correction import (
    Correction,
    LeaveOneOut,
    ScanCalibration,
    Status,
    TransferConfig,
)
from errxfer.services.core.transfer import separate, wrap_channels

Array = NDArray[np.float64]
S = TypeVar("S")


@dataclass(frozen=True)
class QualityConfig:
    """The window (scans with a leave-one-out), the band's probability, and how long NEES must
    stay out of its band before the alarm."""

    window_scans: int = 50
    alarm_s: float = 10.0
    probability: float = 0.95

    def __post_init__(self) -> None:
        if self.window_scans < 1:
            raise ValueError(f"the window needs at least one scan, got {self.window_scans}")
        if not self.alarm_s >= 0:
            raise ValueError(f"alarm_s must be >= 0, got {self.alarm_s}")
        if not 0 < self.probability < 1:
            raise ValueError(f"the band's probability must be in (0, 1), got {self.probability}")


@dataclass(frozen=True)
class ScanResiduals:
    """One scan's leave-one-out sums: Σ e_c² (n,), Σ position error² (m²), Σ NEES, and M."""

    t_s: float
    square: Array
    position_m2: float
    nees: float
    samples: int


@dataclass(frozen=True)
class QualityState:
    """The window's scans (oldest first), and since when (t_s) NEES has been above (+1) or
    below (-1) its band (side 0: inside, or no sample yet)."""

    scans: tuple[ScanResiduals, ...] = ()
    side: int = 0
    out_since_s: float | None = None


@dataclass(frozen=True)
class Quality:
    """What the window says: K samples, RMSE per channel and in position, mean NEES, its band,
    and the alarm with its reason (None while there is no alarm)."""

    samples: int
    rmse: Array
    rmse_position_m: float
    nees: float
    band: tuple[float, float]
    alarm: bool
    reason: str | None
    t_s: float


def nees_band(samples: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """The two-sided `probability` band of the mean of `samples` NEES of `dof` degrees of
    freedom each: χ²_{dof·K}((1 ∓ p)/2) / K."""
    if samples < 1 or dof < 1:
        raise ValueError(f"need samples >= 1 and dof >= 1, got {samples}, {dof}")
    k = dof * samples
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], k)
    return float(lo) / samples, float(hi) / samples


def scan_residuals(t_s: float, residual: Array, nees: Array, range_m: Array) -> ScanResiduals:
    """One scan's sums from its M references' residuals (M, n), NEES (M,) and plot ranges (M,):
    the position error of a residual is e_r in range and r·e_θ (r·e_φ) across it."""
    e = np.asarray(residual, dtype=np.float64)
    if e.ndim != 2 or np.shape(nees) != e.shape[:1] or np.shape(range_m) != e.shape[:1]:
        raise ValueError(
            f"residual (M, n), nees (M,) and range (M,): got {e.shape}, {np.shape(nees)},"
            f" {np.shape(range_m)}"
        )
    metres = e.copy()
    metres[:, 1:] *= np.asarray(range_m, dtype=np.float64)[:, None]
    return ScanResiduals(
        t_s=float(t_s),
        square=np.sum(np.square(e), axis=0),
        position_m2=float(np.sum(np.square(metres))),
        nees=float(np.sum(nees)),
        samples=int(e.shape[0]),
    )


def update(
    state: QualityState, scan: ScanResiduals, config: QualityConfig
) -> tuple[QualityState, Quality]:
    """The window with one more scan's residuals, and what it says (see the module)."""
    scans = (*state.scans, scan)[-config.window_scans :]
    k = sum(s.samples for s in scans)
    dof = scan.square.shape[0]
    square = np.sum([s.square for s in scans], axis=0)
    nees = sum(s.nees for s in scans) / k
    band = nees_band(k, dof, config.probability)
    side = 1 if nees > band[1] else -1 if nees < band[0] else 0
    out_since = None if side == 0 else state.out_since_s if side == state.side else scan.t_s
    elapsed_s = 0.0 if out_since is None else scan.t_s - out_since
    alarm = side != 0 and elapsed_s >= config.alarm_s
    reason = None
    if alarm:
        where, what = ("above", "optimistic") if side > 0 else ("below", "pessimistic")
        reason = (
            f"NEES {nees:.2f} {where} its band [{band[0]:.2f}, {band[1]:.2f}] for"
            f" {elapsed_s:.0f} s: the covariance model (ρ, α, σ) is too {what}"
        )
    quality = Quality(
        samples=k,
        rmse=np.sqrt(square / k),
        rmse_position_m=float(np.sqrt(sum(s.position_m2 for s in scans) / k)),
        nees=float(nees),
        band=band,
        alarm=alarm,
        reason=reason,
        t_s=scan.t_s,
    )
    return QualityState(scans, side, out_since), quality


def own_correction(
    scan_cal: ScanCalibration[S], loo: LeaveOneOut, config: TransferConfig[S]
) -> tuple[Correction, NDArray[np.intp]]:
    """The references' own plots corrected from the others (`leave_one_out`, one scan: arrays
    (M, n)) as a `Correction`, and each one's nearest other reference (M,): the systematic part
    C·δ̄ⁱ at its own geometry, the random part the rest of z - ẑ, ρ to that nearest other."""
    rt = scan_cal.random
    if rt is None or scan_cal.estimate is None:
        raise ValueError("a leave-one-out needs a scan calibrated with its references")
    ref = rt.reference
    systematic = config.channels(ref.z.shape[-1]).c * scan_cal.estimate
    correction = Correction(
        z=loo.z,
        variance=loo.variance,
        systematic=systematic,
        random=wrap_channels(ref.z - systematic - loo.z),
        rho=loo.rho,
        status=Status.CORRECTED,
        reason=None,
        time_offset_s=scan_cal.time_offset_s,
        nearest=loo.nearest,
    )
    return correction, loo.nearest


# -- a reference's scatter against its declared noise -----------------------------------------
# A feed may declare a sigma far from its real noise yet within the contract's bounds (σ_r = 5 m
# on a radar of 50 m; a GPS of 1 m that is 20 m). The leave-one-out above needs two references;
# one reference's own errors tell it too. Its errors δₖ (eq. (4), `reference_error`: plot less
# GPS, of declared variance vₖ, the radar's and the GPS's) are its radar's bias plus noise; the
# bias is the same, or slowly moving, from one sample to the next, so the successive difference
# cancels it, and under the declared noise
#
#     rₖ = (δₖ - δₖ₋₁)² / (vₖ + vₖ₋₁)  ~  χ²₁   per channel            (von Neumann's)
#
# whatever the bias, the calibrator and its estimate (nothing here depends on them). Their
# median over the last W samples, over the median of χ²₁, is the scale ŝ of the real variance
# to the declared (ŝ = 100: the declared σ is ten times too small). The median, not the mean:
# a GPS jump or a spoofed step is one large rₖ (and a persistent offset none after it), and
# moves a median of 21 by one place; only a scatter of most of the window moves it. Its band:
# the j-th of W order statistics of a distribution F has F(X₍ⱼ₎) ~ Beta(j, W + 1 - j), so the
# median (j = (W + 1) / 2) lies in
#
#     [F⁻¹(B⁻¹((1 - p) / 2)), F⁻¹(B⁻¹((1 + p) / 2))] / F⁻¹(1/2)   (F = χ²₁, B = Beta(j, W+1-j))
#
# with probability p when the declared noise is right (consecutive rₖ share a sample, which
# widens it a little: at W = 21, p = 0.99999, 5e-5 a judgement out of it instead of 1e-5,
# Monte-Carlo). W = 21 and that p give [0.045, 5.5]: a σ off by more than a factor ~2.3 up, or
# ~4.7 down, is seen within W + 1 samples of its start (half as many when it changes midway).


CHI2_1_MEDIAN = 0.45493642311957283  # χ²₁'s median: erf(√(m/2)) = 1/2


@dataclass(frozen=True, slots=True)
class ScatterState:
    """A reference's last error δ (n,) and its declared var v (None before one), and the
    ratios rₖ of its last successive differences (k, n), oldest first."""

    last: Array | None = None
    last_var: Array | None = None
    ratios: Array | None = None


def scatter_update(state: ScatterState, delta: Array, var: Array, window: int) -> ScatterState:
    """The reference's sample δ (n,) of declared var v (n,) taken in: rₖ of its difference from
    the last (wrapped), the window kept to its last `window` ratios."""
    delta = np.asarray(delta, dtype=np.float64)
    var = np.asarray(var, dtype=np.float64)
    if state.last is None or state.last_var is None:
        return ScatterState(delta, var, state.ratios)
    r = np.square(separate(delta, state.last)) / (var + state.last_var)
    if state.ratios is None or not state.ratios.size:
        return ScatterState(delta, var, r[None, :])
    return ScatterState(delta, var, np.concatenate((state.ratios[-(window - 1) :], r[None, :])))


def scatter_band(window: int, probability: float) -> tuple[float, float]:
    """The band of ŝ (the median of `window` χ²₁ over χ²₁'s median) with `probability`, the
    declared noise right (see above)."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"the scatter window needs an odd number of samples, got {window}")
    j = (window + 1) // 2
    ends = beta.ppf([(1 - probability) / 2, (1 + probability) / 2], j, window + 1 - j)
    lo, hi = chi2.ppf(ends, 1) / CHI2_1_MEDIAN
    return float(lo), float(hi)


def scatter_scale(state: ScatterState, window: int) -> Array | None:
    """ŝ per channel: the median of the last `window` (odd) ratios over χ²₁'s median; None
    until there are that many."""
    r = state.ratios
    if r is None or r.shape[0] < window:
        return None
    mid = window // 2
    return np.partition(r[-window:], mid, axis=0)[mid] / CHI2_1_MEDIAN
