"""A Scenario as numbers: truth, correlated radar measurements and GPS fixes, and the core's config.

Measurement model (per radar channel, per scan k, per run):

    z_i(k) = polar(p_i(k) - site) + b + n_i(k)          b the scenario's bias, common to all targets
    n_ref ~ N(0, σ²);  n_i = κ_i·n_ref + √(1 - κ_i²)·w_i,  w_i ~ N(0, σ²) independent

so that corr(n_i, n_ref) = κ_i, where κ_i = √ρ_i (`variance_share`) or ρ_i (`coefficient`), and ρ_i
is the scenario's fixed ρ or exp(-α·d_i(k)) with d_i the true distance to the reference, eq. (1).
GPS: the reference's true position plus N(0, σ_g²) in x and y.

The draws are made in one fixed order from the generator, so a seed gives the same noise whatever
ρ is (common random numbers across a ρ sweep).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from schemas.scenario import CalibratorSpec, Scenario
from services.core import calibration as cal
from services.core.correction import TransferConfig
from services.core.geometry import cartesian_to_polar
from services.core.tracking import CvModel
from services.core.transfer import CorrelationModel, Gain, correlation_coefficient, wrap_channels

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Measurements:
    """t_s (K,); truth (K, T, 4) [x, y, vx, vy] in the common frame; z (runs, K, T, 2) polar from
    the radar site; gps_xy (runs, K, 2) the reference's fix in the common frame."""

    t_s: Array
    truth: Array
    z: Array
    gps_xy: Array


def truth_states(scenario: Scenario) -> tuple[Array, Array]:
    """Times (K,) and states (K, T, 4): p(k) = p₀ + v·k·Δt."""
    t = np.arange(scenario.steps, dtype=np.float64) * scenario.dt_s
    p0 = np.array([tg.start_m for tg in scenario.targets])
    v = np.array([tg.velocity_mps for tg in scenario.targets])
    pos = p0[None] + t[:, None, None] * v[None]
    vel = np.broadcast_to(v[None], pos.shape)
    return t, np.concatenate([pos, vel], axis=-1)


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


def simulate(scenario: Scenario, runs: int, rng: np.random.Generator) -> Measurements:
    """Draw `runs` independent realisations of the scenario's measurements."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    t, truth = truth_states(scenario)
    site = np.array([scenario.radar.x_m, scenario.radar.y_m])
    sigma = np.array([scenario.noise.sigma_range_m, scenario.noise.sigma_bearing_rad])
    bias = np.array([scenario.bias.range_m, scenario.bias.bearing_rad])
    ref = reference_index(scenario)

    w = rng.standard_normal((runs, *truth.shape[:2], 2)) * sigma
    g = rng.standard_normal((runs, truth.shape[0], 2)) * scenario.gps.sigma_m

    kappa = correlation_coefficient(
        true_rho(scenario, truth), CorrelationModel(scenario.correlation.model)
    )
    n_ref = w[:, :, ref : ref + 1, :]
    noise = kappa * n_ref + np.sqrt(1.0 - kappa**2) * w
    noise[:, :, ref, :] = w[:, :, ref, :]

    polar = cartesian_to_polar(truth[:, :, :2] - site)
    z = wrap_channels(polar[None] + bias + noise)
    return Measurements(t_s=t, truth=truth, z=z, gps_xy=truth[None, :, ref, :2] + g)


def calibrator(spec: CalibratorSpec) -> cal.Calibrator[Any]:
    """The core calibrator a scenario's `calibrator` entry names."""
    if spec.kind == "cumulative":
        return cal.CumulativeMean()
    if spec.kind == "window":
        return cal.SlidingWindowMean(length=spec.length)
    if spec.kind == "forgetting":
        return cal.ExponentialForgetting(forgetting=spec.factor)
    return cal.RandomWalkKalman(
        process_noise=(spec.q_range_m2_per_s, spec.q_bearing_rad2_per_s),
        initial_sigma=(spec.initial_sigma_range_m, spec.initial_sigma_bearing_rad),
    )


def transfer_config(scenario: Scenario) -> TransferConfig:
    """The correction the scenario asks for, with the scenario's own correlation."""
    corr = scenario.correlation
    return TransferConfig(
        calibrator=calibrator(scenario.calibrator),
        gain=Gain(scenario.gain),
        correlation=CorrelationModel(corr.model),
        rho=corr.rho_pair,
        alpha_per_m=corr.alpha_pair,
        c=scenario.c,
    )


def cv_model(scenario: Scenario) -> CvModel:
    return CvModel(
        accel_sigma_mps2=scenario.tracker.accel_sigma_mps2,
        initial_speed_sigma_mps=scenario.tracker.initial_speed_sigma_mps,
    )
