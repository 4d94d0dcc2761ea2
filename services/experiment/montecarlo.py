"""The paper's Section 6 as a Monte-Carlo, vectorised over runs.

For each ρ, every run draws the scenario's measurements, calls the core's `step` scan by scan (the
same function the streaming correction service calls), and runs two constant-velocity Kalman
filters per corrected target: `kf_raw` on the raw plots with the radar's covariance, `kf_corrected`
on the corrected plots with their own covariance. Four estimates of each non-reference target are
scored against truth: raw, corrected, kf_raw, kf_corrected. Each RMSE pools every non-reference
target, every run and every step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from errxfer.schemas.scenario import Correlation, Scenario
from errxfer.services.config import cv_model, transfer_config
from errxfer.services.core import tracking
from errxfer.services.core.correction import Scan, initial_state, step
from errxfer.services.core.geometry import (
    cartesian_to_polar,
    diagonal_covariance,
    polar_to_cartesian,
    polar_to_cartesian_covariance,
)
from errxfer.services.core.metrics import ESTIMATORS, nees, rmse
from errxfer.services.core.reference import Reference, stack_references
from errxfer.services.core.transfer import wrap_channels
from errxfer.services.simulator.scenario import has_height, reference_indices, simulate

Array = NDArray[np.float64]
Progress = Callable[[int], None]


@dataclass(frozen=True)
class Result:
    """One ρ's figures. `per_step` holds the position RMSE over time (K,) per estimator."""

    scenario: Scenario
    rmse_position_m: dict[str, float]
    rmse_range_m: dict[str, float]
    rmse_bearing_rad: dict[str, float]
    nees: dict[str, float]
    per_step: dict[str, Array]
    t_s: Array

    @property
    def rho(self) -> float | tuple[float, float] | None:
        pair = self.scenario.correlation.rho_pair
        if pair is None:
            return None
        return pair[0] if pair[0] == pair[1] else pair

    def to_json(self) -> dict[str, object]:
        return {
            "rho": self.rho,
            "rmse_position_m": self.rmse_position_m,
            "rmse_range_m": self.rmse_range_m,
            "rmse_bearing_rad": self.rmse_bearing_rad,
            "nees_position": self.nees,
        }


def with_rho(scenario: Scenario, rho: float) -> Scenario:
    """The scenario with a fixed ρ in both channels, its correlation model kept."""
    return scenario.model_copy(
        update={"correlation": Correlation(model=scenario.correlation.model, rho=rho)}
    )


def run(scenario: Scenario, runs: int, seed: int, progress: Progress | None = None) -> Result:
    """Monte-Carlo of one scenario: `runs` runs of `scenario.steps` scans."""
    rng = np.random.default_rng(seed)
    m = simulate(scenario, runs, rng)
    cfg = transfer_config(scenario)
    model = cv_model(scenario)
    (ref,) = reference_indices(scenario)
    others = [i for i in range(len(scenario.targets)) if i != ref]
    n, steps = len(others), scenario.steps
    sensor = scenario.sensor_specs[0]
    if sensor.elevation:
        raise ValueError("the experiment is the paper's 2-D one: give it a 2-D radar")
    if has_height(scenario):
        raise ValueError("the experiment is the paper's flat one: give every height as 0")
    site = np.array([sensor.site.x_m, sensor.site.y_m])
    sigma = np.array([sensor.noise.sigma_range_m, sensor.noise.sigma_bearing_rad])
    ref_sigma = np.broadcast_to(sigma, (runs, 2))
    scan_sigma = np.broadcast_to(sigma, (runs, n, 2))
    raw_cov_polar = diagonal_covariance(np.square(scan_sigma))
    gps_sigma = np.full(runs, scenario.gps.sigma_m)

    z_raw = m.z[:, :, others]  # (runs, K, n, 2)
    z_cor = np.empty_like(z_raw)
    var_cor = np.empty_like(z_raw)
    kf = {name: np.empty((runs, steps, n, 4)) for name in ("kf_raw", "kf_corrected")}
    kf_pos_cov = {name: np.empty((runs, steps, n, 2, 2)) for name in kf}
    filters: dict[str, tuple[Array, Array]] = {}
    state = initial_state(cfg, (runs,))
    for k in range(steps):
        reference = stack_references(
            [Reference(m.z[:, k, ref], ref_sigma, m.gps_xy[:, k, 0] - site, gps_sigma)]
        )
        state, corr = step(
            state, Scan(t_s=float(m.t_s[k]), z=z_raw[:, k], sigma=scan_sigma), reference, cfg
        )
        z_cor[:, k], var_cor[:, k] = corr.z, corr.variance
        inputs = {
            "kf_raw": (z_raw[:, k], raw_cov_polar),
            "kf_corrected": (corr.z, diagonal_covariance(corr.variance)),
        }
        for name, (z, cov) in inputs.items():
            z_xy = polar_to_cartesian(z[..., 0], z[..., 1]).reshape(-1, 2)
            r_xy = polar_to_cartesian_covariance(z[..., 0], z[..., 1], cov).reshape(-1, 2, 2)
            if k == 0:
                x, p = tracking.batch_init(model, z_xy, r_xy)
            else:
                x, p = tracking.batch_predict(model, *filters[name], scenario.dt_s)
                x, p = tracking.batch_update(x, p, z_xy, r_xy)
            filters[name] = (x, p)
            kf[name][:, k] = x.reshape(runs, n, 4)
            kf_pos_cov[name][:, k] = p[:, tracking.POSITION][:, :, tracking.POSITION].reshape(
                runs, n, 2, 2
            )
        if progress is not None:
            progress(1)

    true_xy = m.truth[None, :, others, :2] - site  # (1, K, n, 2)
    true_polar = cartesian_to_polar(true_xy)
    xy = {
        "raw": polar_to_cartesian(z_raw[..., 0], z_raw[..., 1]),
        "corrected": polar_to_cartesian(z_cor[..., 0], z_cor[..., 1]),
        "kf_raw": kf["kf_raw"][..., tracking.POSITION],
        "kf_corrected": kf["kf_corrected"][..., tracking.POSITION],
    }
    polar = {"raw": z_raw, "corrected": z_cor} | {name: cartesian_to_polar(xy[name]) for name in kf}
    pos_cov = {
        "raw": polar_to_cartesian_covariance(z_raw[..., 0], z_raw[..., 1], raw_cov_polar[:, None]),
        "corrected": polar_to_cartesian_covariance(
            z_cor[..., 0], z_cor[..., 1], diagonal_covariance(var_cor)
        ),
    } | kf_pos_cov

    pos_err = {name: xy[name] - true_xy for name in ESTIMATORS}
    polar_err = {name: wrap_channels(polar[name] - true_polar) for name in ESTIMATORS}
    return Result(
        scenario=scenario,
        rmse_position_m={name: float(rmse(e)) for name, e in pos_err.items()},
        rmse_range_m={name: float(rmse(e[..., 0], vector=False)) for name, e in polar_err.items()},
        rmse_bearing_rad={
            name: float(rmse(e[..., 1], vector=False)) for name, e in polar_err.items()
        },
        nees={name: float(np.mean(nees(pos_err[name], pos_cov[name]))) for name in ESTIMATORS},
        per_step={name: rmse(e, axis=(0, 2)) for name, e in pos_err.items()},
        t_s=m.t_s,
    )


def sweep(
    scenario: Scenario,
    rhos: Sequence[float] | None,
    runs: int,
    seed: int,
    progress: Progress | None = None,
) -> list[Result]:
    """One `run` per ρ (the same seed for each: common random numbers); `rhos` None runs the
    scenario's own correlation once."""
    scenarios = [scenario] if rhos is None else [with_rho(scenario, r) for r in rhos]
    return [run(s, runs, seed, progress) for s in scenarios]
