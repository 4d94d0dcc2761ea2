"""The random-error floor of a scenario: the position RMSE the correction reaches once its
calibration has converged (pure: no IO).

With the systematic error known exactly (P⁻ = 0, calibrator weights aᵢ = 0), the total gains are
the random gains, T = G, and `transfer.corrected_variance` leaves a target, per channel,

    var E = σ₂² - 2·Gᵀc + Gᵀ·Σ_v·G,    cᵢ = κ₂ᵢ·σ₂·σᵢ,  Σ_v,ij = κᵢⱼ·σᵢσⱼ + δᵢⱼ·(GPS error of i)

over the M references (the paper's G = √ρ·C from the nearest alone, or the minimum-variance
G* = Σ_v⁻¹·c, simple kriging; one reference: c₁₂ / var v). Projected to the ground at the
target's true position (`geometry.ground_position`, heights known), the trace of the position
covariance is the expected squared position error of one corrected plot (a geodetic scenario's
too: the tracker's exact projection, `frames.plot_on_map`, turns the covariance into the map's
axes, which the trace does not see, and its ground range's slope in the slant range differs
from the flat one's by under 0.2 %: the floor at 50-400 km from a site at the map's origin or
150 km out moves by 0.02-0.16 %, for 6 times the CPU); the floor of a target is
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
    reference_indices,
    relative_to_site,
    true_rho,
    truth_states,
)

Array = NDArray[np.float64]


def floor_rmse_m(scenario: Scenario) -> dict[str, float]:
    """Each non-reference target's random-error floor (m): the RMSE of its corrected horizontal
    position against truth, with the calibration converged (module docstring)."""
    t, truth = truth_states(scenario)
    refs = reference_indices(scenario)
    slant = has_height(scenario)
    positions = np.concatenate([truth[..., :2], heights_at(scenario, t)[..., None]], axis=-1)
    model = tr.CorrelationModel(scenario.correlation.model)
    rho_all = true_rho(scenario, truth)  # (K, T, T, 2)
    squared: list[Array] = []
    for spec in scenario.sensor_specs:
        n = 3 if spec.elevation else 2
        sigma = np.array([spec.noise.sigma_range_m, spec.noise.sigma_bearing_rad])
        if n == 3:
            sigma = np.append(sigma, spec.noise.sigma_elevation_rad)
        rel = relative_to_site(scenario, spec, positions)  # (K, T, 3)
        polar = radar_polar(rel, n, slant)  # (K, T, n)
        _, var_v = reference_error(
            Reference(
                z=polar[:, refs],
                sigma=np.broadcast_to(sigma, polar[:, refs].shape),
                gps_m=rel[:, refs, : 3 if n == 3 or slant else 2],
                gps_sigma_m=np.full((len(t), len(refs)), scenario.gps.sigma_m),
            )
        )  # (K, M, n)
        rho = np.moveaxis(per_channel(rho_all, n)[:, :, refs], -1, 2)  # (K, T, n, M)
        kappa = tr.correlation_coefficient(rho, model)
        kappa_refs = tr.correlation_coefficient(
            np.moveaxis(per_channel(rho_all[:, refs][:, :, refs], n), -1, 1), model
        )  # (K, n, M, M)
        var = sigma**2
        cross = kappa * var[:, None]
        cov_v = kappa_refs * var[:, None, None]
        diagonal = np.arange(len(refs))
        cov_v[..., diagonal, diagonal] = np.moveaxis(var_v, 1, 2)
        cov_v = np.broadcast_to(cov_v[:, None], (*cross.shape, len(refs)))  # (K, T, n, M, M)
        c = per_channel(scenario.c, n)[:, None]
        if scenario.gain == tr.Gain.PAPER:
            distance = np.linalg.norm(
                positions[:, :, None, :2] - positions[:, None, refs, :2], axis=-1
            )
            nearest = distance.argmin(axis=-1)[:, :, None, None] == np.arange(len(refs))
            gain = np.where(nearest, tr.paper_gain(rho, c), 0.0)
        else:
            gain = np.linalg.solve(cov_v, cross[..., None])[..., 0]
        var_e = tr.corrected_variance(var, cross, cov_v, gain, 0.0, 0.0)  # (K, T, n)
        per_target = np.empty(truth.shape[:2])
        for k, i in np.ndindex(*per_target.shape):
            _, cov = ground_position(
                polar[k, i, 0],
                polar[k, i, 1],
                polar[k, i, 2] if n == 3 else None,
                np.diag(var_e[k, i]),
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
