"""A Scenario as numbers: truth, correlated radar measurements and GPS fixes (pure: no IO).

Measurement model (per radar channel, per scan k, per run):

    z_i(k) = polar(p_i(k) - site) + b + n_i(k)          b the scenario's bias, common to all targets

(with a range gain g, the range is r·(1 + g); with a time offset τ, p_i is taken at t_k - τ);
    n_ref ~ N(0, σ²);  n_i = κ_i·n_ref + √(1 - κ_i²)·w_i,  w_i ~ N(0, σ²) independent

so that corr(n_i, n_ref) = κ_i, where κ_i = √ρ_i (`variance_share`) or ρ_i (`coefficient`), and ρ_i
is the scenario's fixed ρ or exp(-α·d_i(k)) with d_i the true distance to the reference, eq. (1).
GPS: the reference's true position plus N(0, σ_g²) in x and y.

The draws are made in one fixed order from the generator, so a seed gives the same noise whatever
ρ is (common random numbers across a ρ sweep).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from errxfer.schemas.scenario import Scenario, SensorSpec
from errxfer.services.core.frames import geodetic_to_local, local_to_geodetic
from errxfer.services.core.geometry import cartesian_to_polar, per_channel
from errxfer.services.core.transfer import CorrelationModel, correlation_coefficient, wrap_channels
from errxfer.services.sites import geodetic_site

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Measurements:
    """t_s (K,); truth (K, T, 4) [x, y, vx, vy] in the common frame; z (runs, K, T, n) polar in
    the radar's frame (n = 3 with elevation); gps_xy (runs, K, 2) the reference's fix in the
    common frame, gps_z (runs, K) its height (3-D, or heights); height (K, T) the targets' true
    heights."""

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
    """States (len(t), T, 4) [x, y, vx, vy] at times t from the first scan."""
    p0 = np.array([tg.start_m for tg in scenario.targets])
    v = np.array([tg.velocity_mps for tg in scenario.targets])
    pos = p0[None] + np.asarray(t_s)[:, None, None] * v[None]
    return np.concatenate([pos, np.broadcast_to(v[None], pos.shape)], axis=-1)


def heights_at(scenario: Scenario, t_s: Array) -> Array:
    """Heights (len(t), T) at times t from the first scan: h = h₀ + climb·t."""
    h0 = np.array([tg.altitude_m for tg in scenario.targets])
    climb = np.array([tg.climb_mps for tg in scenario.targets])
    return h0[None] + np.asarray(t_s)[:, None] * climb[None]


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
    """ρ (K, T, 2) of each target with the reference (the reference's own entry is 1)."""
    corr = scenario.correlation
    shape = (*truth.shape[:2], 2)
    rho_pair = corr.rho_pair
    if rho_pair is not None:
        return np.broadcast_to(np.asarray(rho_pair), shape).copy()
    alpha = np.asarray(corr.alpha_pair)
    ref = reference_index(scenario)
    d = np.linalg.norm(truth[:, :, :2] - truth[:, ref : ref + 1, :2], axis=-1)
    return np.exp(-alpha * d[..., None])


def reference_index(scenario: Scenario) -> int:
    return next(i for i, t in enumerate(scenario.targets) if t.reference)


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
    ref = reference_index(scenario)

    slant = has_height(scenario)  # a 2-D radar then measures slant range
    w = rng.standard_normal((runs, *truth.shape[:2], n)) * sigma
    g = rng.standard_normal((runs, truth.shape[0], 2)) * scenario.gps.sigma_m
    heights = n == 3 or slant
    g_z = rng.standard_normal((runs, truth.shape[0])) * scenario.gps.sigma_m if heights else None

    kappa = correlation_coefficient(
        per_channel(true_rho(scenario, truth), n), CorrelationModel(scenario.correlation.model)
    )
    n_ref = w[:, :, ref : ref + 1, :]
    noise = kappa * n_ref + np.sqrt(1.0 - kappa**2) * w
    noise[:, :, ref, :] = w[:, :, ref, :]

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
        gps_xy=truth[None, :, ref, :2] + g,
        gps_z=None if g_z is None else height[None, :, ref] + g_z,
        height=height,
    )


def relative_to_site(scenario: Scenario, sensor: SensorSpec, p_m: Array) -> Array:
    """Common-frame positions (..., 3) in the radar's own east-north-up frame: the site
    subtracted, or, with a geodetic origin, through WGS-84 into the site's tangent plane."""
    s = sensor.site
    if scenario.feed.gps_origin is None:
        return p_m - np.array([s.x_m, s.y_m, s.z_m])
    lat, lon, alt = np.moveaxis(local_to_geodetic(p_m, scenario.feed.gps_origin), -1, 0)
    return geodetic_to_local(lat, lon, alt, geodetic_site(scenario, sensor))
