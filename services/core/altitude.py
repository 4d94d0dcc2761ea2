"""Heights from SSR Mode C: pressure altitude, the standard atmosphere, and the offset of a
radar's Mode C reports from GPS heights, learned from its references (pure: no IO).

A Mode C report (Mode S alike) is a pressure altitude H_p, not a height: the height at which the
ICAO standard atmosphere (ISA, Doc 7488: 1013.25 hPa and 288.15 K at mean sea level, the
temperature falling 6.5 K/km to the tropopause at 11 km, constant above; heights geopotential)
has the static pressure the aircraft measures, in 100 ft steps (Mode S 25 ft). In geopotential
metres z, with n = g₀/(R·L) = 5.25588:

    p(z) = P₀·(1 - L·z/T₀)ⁿ                      z <= 11 000 m
    p(z) = P₁₁·exp(-g₀·(z - 11 000)/(R·T₁₁))      above (T₁₁ = 216.65 K, P₁₁ = p(11 000))

and H_p = p⁻¹(the pressure there). An atmosphere `qnh_hpa` at mean sea level, ΔT warmer there
than the ISA and with its lapse rate L (the simulator's, `pressure_altitude_m`) puts the
pressure altitude H_p at the geopotential height above mean sea level (equate the two p(z))

    z = (T₀ + ΔT)/L·(1 - a) + a·(1 + ΔT/T₀)·H_p,    a = (P₀/QNH)^(1/n)                  (1)

in the troposphere: exactly linear in H_p. QNH 990 hPa (a = 1.0044) puts every report 196 m too
high; ΔT = 10 K moves it by ΔT/T₀ = 3.47 % of H_p. The geometric height is h = R_E·z/(R_E - z)
(R_E = 6 356 766 m, the ISA's: 16 m more than z at 10 km), and above the ellipsoid h + N (N the
geoid undulation, tens of metres).

What the correction does with it (`altitude_update`, `altitude_at`): a reference reports both
its GPS height y (in the common frame: above the ellipsoid less the map origin's h₀) and, on its
plot, its Mode C H_p. Its geopotential z = g⁻¹(y + h₀), g(z) = R_E·z/(R_E - z), less H_p is by
(1) linear in H_p, exactly (the geoid's N taken inside g: N·2h/R_E, 0.2 m at 10 km):

    g⁻¹(y + h₀) - H_p = b + s·H_p,    b = (T₀ + ΔT)/L·(1 - a) + N,   s = a·(1 + ΔT/T₀) - 1

an offset b (QNH, the geoid) and a slope s (the temperature, and QNH's a - 1: 0.44 % at 990
hPa). The state x = (b, s) is estimated by a Kalman filter from its prior (`altitude_prior`),
each reference sample a measurement of [1, H_p]·x with var σ_GPS,z² + step²/12 (the report's
quantisation, uniform), x a random walk between samples (`AltitudeModel`: QNH drifts ~1 hPa, 8 m,
an hour). A target's Mode C H_t then gives the height g((1 + ŝ)·H_t + b̂) - h₀, of variance

    var h = g'²·([1, H_t]·P·[1, H_t]ᵀ + 2·step²/12),    g' = (R_E/(R_E - z))²

(its own report's rounding, and a level reference's: one error its samples do not average),
whose slope part is what one reference cannot tell: a reference at one height leaves s at its
prior, σ_s = σ_ΔT/T₀ (10 K: 3.47 %), so a target 4 km above or below it is known to 139 m (and
gets it: the tracker's ground range widens by it, ∂d/∂h = -h/d), unless the QNH is given (b
known: the reference's one height gives s); a reference that climbs or descends, or several at
different heights, pin s too. Not corrected: the part of the atmosphere (1) does not hold (a
lapse rate off the standard's; the tropopause: above 11 km the slope is ΔT/T₁₁, not ΔT/T₀, 1.7 %
of the height above it at 15 K), and the offset's change across the ground (a pressure gradient,
~1 hPa, 8 m, per 100 km; a front more; the geoid's slope).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# the ISA (ICAO Doc 7488)
P0_HPA = 1013.25
T0_K = 288.15
LAPSE_K_PER_M = 0.0065
G0 = 9.80665
R_AIR = 287.05287  # J/(kg·K)
EXPONENT = G0 / (R_AIR * LAPSE_K_PER_M)  # n = 5.25588
TROPOPAUSE_M = 11_000.0  # geopotential
T11_K = T0_K - LAPSE_K_PER_M * TROPOPAUSE_M  # 216.65 K
P11_HPA = P0_HPA * (T11_K / T0_K) ** EXPONENT  # 226.32 hPa
EARTH_RADIUS_M = 6_356_766.0  # the ISA's, for geopotential heights
FOOT_M = 0.3048
MODE_C_STEP_M = 100 * FOOT_M  # 30.48 m; Mode S 25 ft


def _pressure(z_m: Array, sea_level_hpa: float, sea_level_k: float) -> Array:
    """The pressure (hPa) at geopotential heights z above mean sea level, in an atmosphere of
    `sea_level_hpa` and `sea_level_k` there, the ISA's lapse rate to z = 11 km, isothermal
    above."""
    t11 = sea_level_k - LAPSE_K_PER_M * TROPOPAUSE_M
    p11 = sea_level_hpa * (t11 / sea_level_k) ** EXPONENT
    below = np.minimum(z_m, TROPOPAUSE_M)
    low = sea_level_hpa * ((sea_level_k - LAPSE_K_PER_M * below) / sea_level_k) ** EXPONENT
    high = p11 * np.exp(-G0 * (np.maximum(z_m, TROPOPAUSE_M) - TROPOPAUSE_M) / (R_AIR * t11))
    return np.where(z_m <= TROPOPAUSE_M, low, high)


def isa_pressure_altitude_m(pressure_hpa: ArrayLike) -> Array:
    """The ISA's pressure altitude (geopotential m) of a static pressure: p⁻¹ (module
    docstring), T₀/L·(1 - (p/P₀)^(1/n)) to the tropopause, 11 000 + R·T₁₁/g₀·ln(P₁₁/p) above."""
    p = np.asarray(pressure_hpa, dtype=np.float64)
    low = T0_K / LAPSE_K_PER_M * (1.0 - (np.maximum(p, P11_HPA) / P0_HPA) ** (1.0 / EXPONENT))
    high = TROPOPAUSE_M + R_AIR * T11_K / G0 * np.log(P11_HPA / np.minimum(p, P11_HPA))
    return np.where(p >= P11_HPA, low, high)


def geopotential_m(height_m: ArrayLike) -> Array:
    """A geometric height above mean sea level -> geopotential height, R_E·h/(R_E + h)."""
    h = np.asarray(height_m, dtype=np.float64)
    return EARTH_RADIUS_M * h / (EARTH_RADIUS_M + h)


def standard_height_m(pressure_altitude_m: ArrayLike) -> Array:
    """g(H): the geometric height of a pressure altitude in the ISA, R_E·H/(R_E - H) (the
    inverse of `geopotential_m`)."""
    h = np.asarray(pressure_altitude_m, dtype=np.float64)
    return EARTH_RADIUS_M * h / (EARTH_RADIUS_M - h)


def pressure_altitude_m(
    height_msl_m: ArrayLike, qnh_hpa: float = P0_HPA, delta_t_k: float = 0.0
) -> Array:
    """What an altimeter set to 1013.25 hPa reads at a geometric height above mean sea level, in
    an atmosphere of sea-level pressure `qnh_hpa`, ΔT warmer than the ISA at sea level, the
    ISA's lapse rate to the tropopause (module docstring; unquantised)."""
    z = geopotential_m(height_msl_m)
    return isa_pressure_altitude_m(_pressure(z, qnh_hpa, T0_K + delta_t_k))


def quantised(altitude_m: ArrayLike, step_m: float = MODE_C_STEP_M) -> Array:
    """A pressure altitude as reported, in steps (Mode C 100 ft, Mode S 25 ft)."""
    return step_m * np.round(np.asarray(altitude_m, dtype=np.float64) / step_m)


@dataclass(frozen=True)
class AltitudeModel:
    """What is known of a range's atmosphere before any reference reports, and how fast it
    changes (module docstring; the names the scenario's `PressureAltitude` uses).

    `qnh_hpa`: the sea-level pressure, if known (an airfield's METAR), to `sigma_qnh_hpa`;
    unknown, the offset's prior is `unknown_offset_m` wide (learned from the first reference
    sample). `delta_t_k` ± `sigma_delta_t_k`: the air's temperature off the ISA's (10 K: a
    slope of 3.5 %). `geoid_m`: the geoid's undulation N (mean sea level above the ellipsoid;
    EGM2008 at the range). The drifts are a random walk's sd over an hour (QNH 1 hPa, ΔT 1 K);
    `step_m` the reports' quantisation. A sample `gate_sd` sd off is not taken, unless it is
    the `gate_run`-th so in a row (`altitude_update`)."""

    qnh_hpa: float | None = None
    sigma_qnh_hpa: float = 1.0
    delta_t_k: float = 0.0
    sigma_delta_t_k: float = 10.0
    geoid_m: float = 0.0
    unknown_offset_m: float = 10_000.0
    offset_drift_m_per_h: float = 10.0
    slope_drift_per_h: float = 1.0 / T0_K
    step_m: float = MODE_C_STEP_M
    gate_sd: float = 5.0
    gate_run: int = 5

    def __post_init__(self) -> None:
        sigmas = (
            self.sigma_qnh_hpa,
            self.sigma_delta_t_k,
            self.offset_drift_m_per_h,
            self.slope_drift_per_h,
            self.step_m,
        )
        if not all(math.isfinite(v) and v >= 0 for v in sigmas) or not self.unknown_offset_m > 0:
            raise ValueError(f"an altitude model's sigmas must be finite and >= 0: {self}")
        if not self.gate_sd > 0 or self.gate_run < 1:
            raise ValueError(f"an altitude model's gate must be > 0 sd and >= 1 sample: {self}")
        if self.qnh_hpa is not None and not 800.0 <= self.qnh_hpa <= 1100.0:
            raise ValueError(f"QNH {self.qnh_hpa} hPa is not a sea-level pressure")


@dataclass(frozen=True)
class AltitudeState:
    """The offset's estimate x = (b, s), its covariance P (2, 2), the time of its last sample
    (NaN: none yet, the prior), how many samples it has, the common frame's h₀ (its heights
    are above the ellipsoid less it), and the samples refused in a row since the last taken."""

    x: Array
    p: Array
    t_s: float
    samples: int
    origin_height_m: float = 0.0
    refused: int = 0


def altitude_prior(model: AltitudeModel, origin_height_m: float = 0.0) -> AltitudeState:
    """x = (b, s) before any sample, from (1) (module docstring): with T₀' = T₀ + ΔT and
    a = (P₀/QNH)^(1/n),

        b = T₀'/L·(1 - a) + N,    s = a·T₀'/T₀ - 1,

    P = J·diag(σ_QNH², σ_ΔT²)·Jᵀ, J = ∂(b, s)/∂(QNH, ΔT) = [[T₀'a/(L·n·QNH), (1 - a)/L],
    [-aT₀'/(T₀·n·QNH), a/T₀]] (8.3 m/hPa, 3.5 % per 10 K). Without a QNH, b takes the ISA's
    (a = 1) and `unknown_offset_m` as its sd; s keeps its sd a/T₀·σ_ΔT."""
    qnh = P0_HPA if model.qnh_hpa is None else model.qnh_hpa
    t0 = T0_K + model.delta_t_k
    a = (P0_HPA / qnh) ** (1.0 / EXPONENT)
    x = np.array([t0 / LAPSE_K_PER_M * (1.0 - a) + model.geoid_m, a * t0 / T0_K - 1.0])
    j = np.array(
        [
            [t0 * a / (LAPSE_K_PER_M * EXPONENT * qnh), (1.0 - a) / LAPSE_K_PER_M],
            [-a * t0 / (T0_K * EXPONENT * qnh), a / T0_K],
        ]
    )
    p = j @ np.diag([model.sigma_qnh_hpa**2, model.sigma_delta_t_k**2]) @ j.T
    if model.qnh_hpa is None:
        p[0, :] = p[:, 0] = 0.0
        p[0, 0] = model.unknown_offset_m**2
    return AltitudeState(x, p, math.nan, 0, origin_height_m)


def altitude_update(
    state: AltitudeState,
    pressure_altitude: float,
    height_m: float,
    var_height_m2: float,
    t_s: float,
    model: AltitudeModel,
) -> AltitudeState:
    """One reference sample: its Mode C `pressure_altitude` (m) and its GPS height (common
    frame, of variance `var_height_m2`) at t_s. Predict from the last sample (P += Q·Δt, Q the
    drifts' per second; none from the prior), then the Kalman update with H = [1, H_p] on
    g⁻¹(y + h₀) - H_p, of variance var + step²/12, in Joseph form.

    A sample whose innovation ν is beyond `gate_sd` of its sd √S (a garbled report: a Gillham
    code's error jumps by 500 ft and more; a GPS jump) is not taken: the state as it was,
    `refused` one more. The `gate_run`-th in a row is: the offset has moved (an altimeter
    reset, another aircraft on the code), and the estimate starts again from its prior with
    it, so that it is not held out for good."""
    p = state.p
    if state.samples:
        dt = max(t_s - state.t_s, 0.0) / 3600.0
        p = p + np.diag([model.offset_drift_m_per_h**2, model.slope_drift_per_h**2]) * dt
    h = np.array([1.0, pressure_altitude])
    y = float(geopotential_m(height_m + state.origin_height_m)) - pressure_altitude
    r = var_height_m2 + model.step_m**2 / 12.0
    nu, s = y - float(h @ state.x), float(h @ p @ h) + r
    if state.samples and nu * nu > model.gate_sd**2 * s:
        if state.refused + 1 < model.gate_run:
            return dataclasses.replace(state, refused=state.refused + 1)
        state = altitude_prior(model, state.origin_height_m)
        p, nu, s = state.p, y - float(h @ state.x), float(h @ state.p @ h) + r
    k = p @ h / s
    x = state.x + k * nu
    a = np.eye(2) - np.outer(k, h)
    p = a @ p @ a.T + r * np.outer(k, k)
    last = t_s if not state.samples else max(t_s, state.t_s)
    return AltitudeState(x, 0.5 * (p + p.T), last, state.samples + 1, state.origin_height_m)


def altitude_at(
    state: AltitudeState, model: AltitudeModel, pressure_altitude: ArrayLike
) -> tuple[Array, Array]:
    """Targets' Mode C (m, (N,)) -> their heights in the common frame and the variances:
    g((1 + ŝ)·H + b̂) - h₀ and g'²·([1, H]·P·[1, H]ᵀ + 2·step²/12): the target's own report's
    rounding, and once more a reference's, which while it flies level is one error its samples
    do not average (`altitude_update` takes them as independent: P alone would claim it gone)."""
    hp = np.asarray(pressure_altitude, dtype=np.float64)
    b, s = state.x
    z = (1.0 + s) * hp + b
    var = state.p[0, 0] + 2.0 * state.p[0, 1] * hp + state.p[1, 1] * hp * hp
    slope = (EARTH_RADIUS_M / (EARTH_RADIUS_M - z)) ** 2
    height = standard_height_m(z) - state.origin_height_m
    return height, slope**2 * (var + model.step_m**2 / 6.0)
