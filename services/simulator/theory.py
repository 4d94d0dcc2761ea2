"""The random-error floor of a scenario: the position RMSE the correction reaches once its
calibration has converged (pure: no IO).

With the systematic error known exactly (P⁻ = 0, calibrator weight a = 0), the total gain is the
random gain, T = G, and `transfer.corrected_variance` leaves target 2, per channel,

    var E = σ₂² - 2·G·c₁₂ + G²·var v,    c₁₂ = κ·σ₁·σ₂,  var v = σ₁² + (GPS error in the channel)

(the paper's G = √ρ·C, or the minimum-variance G* = c₁₂ / var v). Projected to the ground at the
target's true position (`geometry.ground_position`, heights known), the trace of the position
covariance is the expected squared position error of one corrected plot; the floor of a target is
√(mean over scans and sensors of that trace). What remains above it on a live RMSE is the
calibration's own error, largest in the first scans.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from errxfer.schemas.scenario import Scenario
from errxfer.services.core import transfer as tr
from errxfer.services.core.geometry import ground_position, per_channel
from errxfer.services.core.reference import Reference, reference_error
from errxfer.services.simulator.scenario import (
    has_height,
    heights_at,
    radar_polar,
    reference_index,
    relative_to_site,
    true_rho,
    truth_states,
)

Array = NDArray[np.float64]


def floor_rmse_m(scenario: Scenario) -> dict[str, float]:
    """Each non-reference target's random-error floor (m): the RMSE of its corrected horizontal
    position against truth, with the calibration converged (module docstring)."""
    t, truth = truth_states(scenario)
    ref = reference_index(scenario)
    slant = has_height(scenario)
    positions = np.concatenate([truth[..., :2], heights_at(scenario, t)[..., None]], axis=-1)
    model = tr.CorrelationModel(scenario.correlation.model)
    squared: list[Array] = []
    for spec in scenario.sensor_specs:
        n = 3 if spec.elevation else 2
        sigma = np.array([spec.noise.sigma_range_m, spec.noise.sigma_bearing_rad])
        if n == 3:
            sigma = np.append(sigma, spec.noise.sigma_elevation_rad)
        rel = relative_to_site(scenario, spec, positions)  # (K, T, 3)
        polar = radar_polar(rel, n, slant)  # (K, T, n)
        gps = rel[:, ref, : 3 if n == 3 or slant else 2]
        _, var_v = reference_error(
            Reference(
                z=polar[:, ref],
                sigma=np.broadcast_to(sigma, polar[:, ref].shape),
                gps_m=gps,
                gps_sigma_m=np.full(len(t), scenario.gps.sigma_m),
            )
        )
        rho = per_channel(true_rho(scenario, truth), n)  # (K, T, n)
        kappa = tr.correlation_coefficient(rho, model)
        c = per_channel(scenario.c, n)
        cross = kappa * sigma**2
        var_v = np.broadcast_to(var_v[:, None, :], rho.shape)
        converged = np.zeros(rho.shape)  # P⁻ = 0 and a = 0
        if scenario.gain == tr.Gain.PAPER:
            gain = tr.paper_gain(rho, c)
        else:
            gain = tr.mmse_gain(cross, var_v, c, converged, converged)
        var = tr.corrected_variance(sigma**2, cross, var_v, gain, c, converged)  # (K, T, n)
        per_target = np.empty(truth.shape[:2])
        for k, i in np.ndindex(*per_target.shape):
            _, cov = ground_position(
                polar[k, i, 0],
                polar[k, i, 1],
                polar[k, i, 2] if n == 3 else None,
                np.diag(var[k, i]),
                height_m=rel[k, i, 2],
                slant=slant,
            )
            per_target[k, i] = np.trace(cov)
        squared.append(per_target)
    mean = np.mean(squared, axis=(0, 1))
    return {
        target.id: float(np.sqrt(mean[i]))
        for i, target in enumerate(scenario.targets)
        if not target.reference
    }
