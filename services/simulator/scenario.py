"""A Scenario as numbers: truth, correlated radar measurements and GPS fixes (pure: no IO).

Measurement model (per radar channel, per scan k, per run):

    z_i(k) = polar(p_i(k) - site) + b + n_i(k)          b the scenario's bias, common to all targets

(with a range gain g, the range is r·(1 + g); with a time offset τ, p_i is taken at t_k - τ);
the noise of all T targets of a scan is jointly Gaussian, per channel,

    n(k) ~ N(0, K(k)),    K_ij = κ(ρ_ij)·σ²,    n = σ·L·w,  L·Lᵀ = [κ(ρ_ij)],  w ~ N(0, I)

with κ = √ρ (`variance_share`) or ρ (`coefficient`), and ρ_ij the scenario's fixed ρ or
exp(-α·d_ij(k)), d_ij the true distance between targets i and j, eq. (1). L is the Cholesky factor
with the references first (then the others, each in the order of `targets`): with one reference,
n_ref = σ·w_ref and n_i = κ_i·n_ref + √(1 - κ_i²)·σ·w_i for a single other target, as before.
GPS: each reference's true position plus its own N(0, σ_g²) in x and y.

Trajectories: each target from its start at its velocity through its legs (straight, or a
coordinated turn: constant speed, the velocity turning at ω), then straight on.

The draws are made in one fixed order from the generator, so a seed gives the same noise whatever
ρ is (common random numbers across a ρ sweep).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from errxfer.schemas.scenario import Scenario, SensorSpec, TargetSpec
from errxfer.services.core.altitude import FOOT_M, pressure_altitude_m, quantised
from errxfer.services.core.frames import beyond_horizon, geodetic_to_local, map_to_geodetic
from errxfer.services.core.geometry import cartesian_to_polar, per_channel
from errxfer.services.core.transfer import CorrelationModel, correlation_coefficient, wrap_channels
from errxfer.services.sites import geodetic_site

Array = NDArray[np.float64]
CHUNK_ELEMENTS = 1 << 22  # the correlation factors of this many numbers at a time: bounded memory


@dataclass(frozen=True, slots=True)
class Measurements:
    """t_s (K,); truth (K, T, 4) [x, y, vx, vy] in the common frame; z (runs, K, T, n) polar in
    the radar's frame (n = 3 with elevation); gps_xy (runs, K, R, 2) the R references' fixes in
    the common frame (in `reference_indices` order), gps_z (runs, K, R) their heights (3-D, or
    heights); height (K, T) the targets' true heights."""

    t_s: Array
    truth: Array
    z: Array
    gps_xy: Array
    gps_z: Array | None = None
    height: Array | None = None


def truth_states(scenario: Scenario) -> tuple[Array, Array]:
    """Scan times (K,) from 0 and states (K, T, 4): p(k) = p₀ + v·k·Δt."""
    t = np.arange(scenario.steps, dtype=np.float64) * scenario.dt_s
    return t, states_at(scenario, t)


def states_at(scenario: Scenario, t_s: Array) -> Array:
    """States (len(t), T, 4) [x, y, vx, vy] at times t from the first scan (`flight`)."""
    t = np.asarray(t_s, dtype=np.float64)
    return np.stack([flight(target, t) for target in scenario.targets], axis=1)


def flight(target: TargetSpec, t_s: Array) -> Array:
    """One target's states (len(t), 4) at times t from the first scan: straight from its start at
    its velocity (before 0 too), through each leg from the leg's start, straight after the last."""
    p = np.array(target.start_m, dtype=np.float64)
    v = np.array(target.velocity_mps, dtype=np.float64)
    out = np.concatenate(_advance(p, v, 0.0, t_s), axis=-1)
    t0 = 0.0
    for leg in target.legs:
        if leg.velocity_mps is not None:
            v = np.array(leg.velocity_mps, dtype=np.float64)
        on = t_s >= t0
        out[on] = np.concatenate(_advance(p, v, leg.turn_rate_rad_per_s, t_s[on] - t0), axis=-1)
        p, v = (a[0] for a in _advance(p, v, leg.turn_rate_rad_per_s, np.array([leg.duration_s])))
        t0 += leg.duration_s
    after = t_s >= t0
    out[after] = np.concatenate(_advance(p, v, 0.0, t_s[after] - t0), axis=-1)
    return out


def _advance(p: Array, v: Array, omega: float, dt: Array) -> tuple[Array, Array]:
    """Position and velocity (len(dt), 2) dt after (p, v) at turn rate ω: straight for ω = 0,
    else v(dt) = R(ω·dt)·v and p(dt) = p + [[sin, cos - 1], [1 - cos, sin]](ω·dt)·v / ω."""
    dt = np.asarray(dt, dtype=np.float64)[:, None]
    if omega == 0.0:
        return p + dt * v, np.broadcast_to(v, (dt.shape[0], 2)).copy()
    s, c = np.sin(omega * dt), np.cos(omega * dt)
    vx, vy = v
    pos = p + np.concatenate([s * vx - (1 - c) * vy, (1 - c) * vx + s * vy], axis=-1) / omega
    return pos, np.concatenate([c * vx - s * vy, s * vx + c * vy], axis=-1)


def heights_at(scenario: Scenario, t_s: Array) -> Array:
    """Heights (len(t), T) at times t from the first scan: h = h₀ + climb·t."""
    h0 = np.array([tg.altitude_m for tg in scenario.targets])
    climb = np.array([tg.climb_mps for tg in scenario.targets])
    return h0[None] + np.asarray(t_s)[:, None] * climb[None]


def mode_c(scenario: Scenario, height_m: Array) -> Array:
    """What targets at heights (common frame) report as Mode C: the height itself, or with
    `feed.pressure_altitude` its pressure altitude (above mean sea level: the height plus the
    map origin's, less the geoid's undulation; `core.altitude.pressure_altitude_m`), quantised."""
    spec = scenario.feed.pressure_altitude
    if spec is None:
        return np.asarray(height_m, dtype=np.float64)
    origin = scenario.feed.gps_origin
    msl = np.asarray(height_m) + (0.0 if origin is None else origin[2]) - spec.geoid_m
    reported = pressure_altitude_m(msl, spec.qnh_hpa, spec.delta_t_k)
    return quantised(reported, spec.step_ft * FOOT_M) if spec.step_ft else reported


def has_height(scenario: Scenario) -> bool:
    """Whether any target flies at a height or any site stands at one: a 2-D radar's slant
    range then differs from the ground range, and GPS fixes carry a height."""
    targets = any(t.altitude_m != 0.0 or t.climb_mps != 0.0 for t in scenario.targets)
    return targets or any(s.site.z_m != 0.0 for s in scenario.sensor_specs)


def radar_polar(rel_m: Array, channels: int, slant: bool) -> Array:
    """What a radar measures of positions (..., 3) in its east-north-up frame: (r, θ[, φ]),
    r the slant range |p| for a 3-D radar and for a 2-D one when `slant`, else the ground range
    √(x² + y²)."""
    return cartesian_to_polar(rel_m if channels == 3 or slant else rel_m[..., :2])[..., :channels]


def true_rho(scenario: Scenario, truth: Array) -> Array:
    """ρ (K, T, T, 2) between every pair of targets (1 on the diagonal)."""
    corr = scenario.correlation
    k, t = truth.shape[:2]
    rho_pair = corr.rho_pair
    if rho_pair is not None:
        rho = np.broadcast_to(np.asarray(rho_pair), (k, t, t, 2)).copy()
        rho[:, np.arange(t), np.arange(t)] = 1.0
        return rho
    alpha = np.asarray(corr.alpha_pair)
    d = np.linalg.norm(truth[:, :, None, :2] - truth[:, None, :, :2], axis=-1)
    return np.exp(-alpha * d[..., None])


def reference_indices(scenario: Scenario) -> list[int]:
    """The references' indices in `targets`."""
    return [i for i, t in enumerate(scenario.targets) if t.reference]


def semidefinite_cholesky(a: Array) -> Array:
    """L (..., T, T) lower triangular with L·Lᵀ = a for symmetric positive semi-definite a: the
    Cholesky–Banachiewicz recursion, a column under a zero pivot set to 0 (so ρ = 1, a perfect
    correlation, gives n_j = n_i)."""
    t = a.shape[-1]
    chol = np.zeros_like(a)
    for j in range(t):
        row = chol[..., j, :j]
        pivot = np.sqrt(np.maximum(a[..., j, j] - np.sum(row * row, axis=-1), 0.0))
        chol[..., j, j] = pivot
        below = a[..., j + 1 :, j] - np.einsum("...ik,...k->...i", chol[..., j + 1 :, :j], row)
        safe = np.where(pivot > 0, pivot, 1.0)[..., None]
        chol[..., j + 1 :, j] = np.where(pivot[..., None] > 0, below / safe, 0.0)
    return chol


def simulate(
    scenario: Scenario, runs: int, rng: np.random.Generator, sensor: SensorSpec | None = None
) -> Measurements:
    """Draw `runs` independent realisations of one sensor's measurements (default: the first).

    A 2-D radar's range is the slant range when the scenario has heights (`has_height`), and
    the reference's GPS fixes then carry a height (`gps_z`), as a 3-D radar's always do."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    spec = sensor or scenario.sensor_specs[0]
    t, truth = truth_states(scenario)
    n = 3 if spec.elevation else 2
    sigma = np.array([spec.noise.sigma_range_m, spec.noise.sigma_bearing_rad])
    bias = np.array([spec.bias.range_m, spec.bias.bearing_rad])
    if n == 3:
        sigma = np.append(sigma, spec.noise.sigma_elevation_rad)
        bias = np.append(bias, spec.bias.elevation_rad)
    refs = reference_indices(scenario)
    k_scans, r_refs = truth.shape[0], len(refs)

    slant = has_height(scenario)  # a 2-D radar then measures slant range
    w = rng.standard_normal((runs, *truth.shape[:2], n)) * sigma
    g = rng.standard_normal((runs, k_scans, r_refs, 2)) * scenario.gps.sigma_m
    heights = n == 3 or slant
    g_z = rng.standard_normal((runs, k_scans, r_refs)) * scenario.gps.sigma_m if heights else None

    order = refs + [i for i in range(truth.shape[1]) if i not in refs]
    model = CorrelationModel(scenario.correlation.model)
    noise = np.empty_like(w)
    chunk = max(1, CHUNK_ELEMENTS // (n * truth.shape[1] ** 2))  # scans whose T×T factors at once
    for k in range(0, k_scans, chunk):
        part = truth[k : k + chunk, order]
        kappa = correlation_coefficient(per_channel(true_rho(scenario, part), n), model)
        chol = semidefinite_cholesky(np.moveaxis(kappa, -1, 1))  # (K, n, T, T)
        noise[:, k : k + chunk, order] = np.einsum(
            "kcij,rkjc->rkic", chol, w[:, k : k + chunk, order]
        )

    # The radar's clock runs τ ahead: the plot stamped t is of the target at t - τ; its range is
    # off by g·r besides the offsets.
    t_seen = t - spec.bias.time_offset_s
    seen = np.concatenate(
        [states_at(scenario, t_seen)[..., :2], heights_at(scenario, t_seen)[..., None]], axis=-1
    )
    polar = radar_polar(relative_to_site(scenario, spec, seen), n, slant)
    polar[..., 0] *= 1.0 + spec.bias.range_gain
    z = wrap_channels(polar[None] + bias + noise)
    height = heights_at(scenario, t)
    return Measurements(
        t_s=t,
        truth=truth,
        z=z,
        gps_xy=truth[None, :, refs, :2] + g,
        gps_z=None if g_z is None else height[None, :, refs] + g_z,
        height=height,
    )


def detection_times(
    scenario: Scenario, sensor: SensorSpec, t_s: Array, iterations: int = 6
) -> Array:
    """(len(t), T): when a rotating radar's beam, turning clockwise from north once a scan,
    passes each target in the scan that begins at t_k: the t with

        t = t_k + (a(t) / 2π)·Δt,    a(t) ∈ [0, 2π) the target's azimuth clockwise from north

    in the radar's own frame, of the target it sees at t (at t - τ with a time offset τ,
    `simulate`'s convention). Solved by fixed-point iteration from t_k: each step shrinks the
    error by the target's angular rate times Δt/2π (5e-3 for an airliner at 100 km in a 12 s
    scan), so a few steps leave nanoseconds; a target just west of north may be seen at the
    scan's very end."""
    t_k = np.asarray(t_s, dtype=np.float64)[:, None]
    t = np.broadcast_to(t_k, (t_k.shape[0], len(scenario.targets))).copy()
    for _ in range(iterations):
        rel = relative_to_site(
            scenario, sensor, positions_at(scenario, t - sensor.bias.time_offset_s)
        )
        azimuth = np.mod(np.arctan2(rel[..., 0], rel[..., 1]), 2 * np.pi)
        t = t_k + azimuth / (2 * np.pi) * scenario.dt_s
    return t


def positions_at(scenario: Scenario, t_s: Array) -> Array:
    """Positions (K, T, 3) [x, y, h] in the common frame, target i at its own times t[:, i]."""
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.stack([flight(tg, t[:, i])[:, :2] for i, tg in enumerate(scenario.targets)], axis=1)
    h0 = np.array([tg.altitude_m for tg in scenario.targets])
    climb = np.array([tg.climb_mps for tg in scenario.targets])
    return np.concatenate([xy, (h0 + t * climb)[..., None]], axis=-1)


def relative_to_site(scenario: Scenario, sensor: SensorSpec, p_m: Array) -> Array:
    """Common-frame positions (..., 3) in the radar's own east-north-up frame: the site
    subtracted, or, with a geodetic origin, from the map (`frames.map_to_geodetic`: heights above
    the ellipsoid) through WGS-84 into the site's tangent plane."""
    s = sensor.site
    if scenario.feed.gps_origin is None:
        return p_m - np.array([s.x_m, s.y_m, s.z_m])
    lat, lon, alt = np.moveaxis(map_to_geodetic(p_m, scenario.feed.gps_origin), -1, 0)
    return geodetic_to_local(lat, lon, alt, geodetic_site(scenario, sensor))


def hidden(scenario: Scenario, sensor: SensorSpec, t_s: Array) -> NDArray[np.bool_]:
    """(K, T): whether each target, at its own times t[:, i], is below the radar's horizon (the
    4/3 Earth, `frames.beyond_horizon`): never on a flat scenario's map, which has no Earth."""
    if scenario.feed.gps_origin is None:
        return np.zeros(np.shape(t_s), dtype=bool)
    where = map_to_geodetic(positions_at(scenario, t_s), scenario.feed.gps_origin)
    return beyond_horizon(geodetic_site(scenario, sensor), *np.moveaxis(where, -1, 0))
