"""The paper's Section 6 as a Monte-Carlo, vectorised over runs, with any number of references.

For each ρ, every run draws the scenario's measurements, calls the core's `calibrate` and `apply`
scan by scan (the two halves of `step`, which the streaming correction service calls), with
every reference of the scan, and runs two constant-velocity Kalman filters per corrected target:
`kf_raw` on the raw plots with the radar's covariance, `kf_corrected` on the corrected plots with
their own covariance. Four estimates of each non-reference target are scored against truth: raw,
corrected, kf_raw, kf_corrected. Each RMSE pools every non-reference target, every run and every
step.

With M ≥ 2 references it also scores:
- `nearest`: each target corrected from the reference nearest to it alone (by the distance from
  its plot to each reference's GPS, scan by scan), each reference calibrating a one-reference
  correction of its own; and every one-reference correction over all the targets
  (`single_rmse_position_m`), so the best single reference is known;
- the leave-one-out figures (`LeaveOneOutScore`): each reference corrected from the others, its
  position error against its own GPS (what a live system sees, truth-free) and against its truth;
- α of eq. (1) fitted from the references' pairs (`spatial`), over every run and scan.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from errxfer.schemas.scenario import Correlation, Scenario
from errxfer.services.config import cv_model, transfer_config
from errxfer.services.core import spatial, tracking
from errxfer.services.core.correction import (
    Correction,
    SensorState,
    TransferConfig,
    apply,
    calibrate,
    initial_state,
    leave_one_out,
)
from errxfer.services.core.geometry import (
    cartesian_to_polar,
    diagonal_covariance,
    polar_to_cartesian,
    polar_to_cartesian_covariance,
)
from errxfer.services.core.metrics import ESTIMATORS, nees, rmse
from errxfer.services.core.reference import Reference, stack_references
from errxfer.services.core.transfer import CorrelationModel, wrap_channels
from errxfer.services.simulator.scenario import has_height, reference_indices, simulate

Array = NDArray[np.float64]
Progress = Callable[[int], None]
NEAREST = "nearest"  # the one-reference correction from the target's nearest reference


@dataclass(frozen=True)
class LeaveOneOutScore:
    """Each reference corrected from the others: its position RMSE against its own GPS (truth-free,
    the GPS error included), against its truth, and the mean NEES of the residual in polar
    (dof n, 2), with the per-step RMSE against GPS (K,)."""

    rmse_position_m_vs_gps: float
    rmse_position_m_vs_truth: float
    nees: float
    per_step: Array

    def to_json(self) -> dict[str, float]:
        return {
            "rmse_position_m_vs_gps": self.rmse_position_m_vs_gps,
            "rmse_position_m_vs_truth": self.rmse_position_m_vs_truth,
            "nees": self.nees,
        }


@dataclass(frozen=True)
class Result:
    """One ρ's figures. `per_step` holds the position RMSE over time (K,) per estimator. With
    several references: `single_rmse_position_m` per reference id, `leave_one_out`, and the
    fitted α (`alpha`); else these are empty or None."""

    scenario: Scenario
    rmse_position_m: dict[str, float]
    rmse_range_m: dict[str, float]
    rmse_bearing_rad: dict[str, float]
    nees: dict[str, float]
    per_step: dict[str, Array]
    t_s: Array
    single_rmse_position_m: dict[str, float]
    leave_one_out: LeaveOneOutScore | None = None
    alpha: spatial.AlphaEstimate | None = None

    @property
    def estimators(self) -> tuple[str, ...]:
        """The estimators scored: the core's, and `nearest` beside `corrected` with M ≥ 2."""
        return tuple(e for e in (*ESTIMATORS[:2], NEAREST, *ESTIMATORS[2:]) if e in self.nees)

    @property
    def rho(self) -> float | tuple[float, float] | None:
        pair = self.scenario.correlation.rho_pair
        if pair is None:
            return None
        return pair[0] if pair[0] == pair[1] else pair

    def to_json(self) -> dict[str, object]:
        doc: dict[str, object] = {
            "rho": self.rho,
            "rmse_position_m": self.rmse_position_m,
            "rmse_range_m": self.rmse_range_m,
            "rmse_bearing_rad": self.rmse_bearing_rad,
            "nees_position": self.nees,
        }
        if self.single_rmse_position_m:
            doc["single_reference_rmse_position_m"] = self.single_rmse_position_m
        if self.leave_one_out is not None:
            doc["leave_one_out"] = self.leave_one_out.to_json()
        if self.alpha is not None:
            doc["alpha_fitted_per_m"] = {
                "alpha_per_m": self.alpha.alpha_per_m.tolist(),
                "sd_per_m": self.alpha.sd_per_m.tolist(),
                "pairs": self.alpha.pairs,
            }
        return doc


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
    refs = reference_indices(scenario)
    others = [i for i in range(len(scenario.targets)) if i not in refs]
    n, steps, many = len(others), scenario.steps, len(refs) > 1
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
    gps_xy = m.gps_xy - site  # (runs, K, M, 2) in the radar's frame

    z_raw = m.z[:, :, others]  # (runs, K, n, 2)
    names = ("corrected", NEAREST) if many else ("corrected",)
    z_cor = {name: np.empty_like(z_raw) for name in names}
    var_cor = {name: np.empty_like(z_raw) for name in names}
    single_z = np.empty((len(refs), *z_raw.shape)) if many else None
    loo_z = np.empty((runs, steps, len(refs), 2))
    loo_nees = np.empty((runs, steps, len(refs)))
    kf = {name: np.empty((runs, steps, n, 4)) for name in ("kf_raw", "kf_corrected")}
    kf_pos_cov = {name: np.empty((runs, steps, n, 2, 2)) for name in kf}
    filters: dict[str, tuple[Array, Array]] = {}
    state = initial_state(cfg, (runs,))
    singles = [initial_state(cfg, (runs,)) for _ in refs] if many else []
    fit = spatial.alpha_fit_init(2, CorrelationModel(scenario.correlation.model))
    for k in range(steps):
        one = [
            Reference(z=m.z[:, k, i], sigma=ref_sigma, gps_m=gps_xy[:, k, j], gps_sigma_m=gps_sigma)
            for j, i in enumerate(refs)
        ]
        t = float(m.t_s[k])
        state, scan_cal = calibrate(state, stack_references(one), t, cfg)
        corr = apply(scan_cal, z_raw[:, k], scan_sigma, cfg)
        z_cor["corrected"][:, k], var_cor["corrected"][:, k] = corr.z, corr.variance
        if many:
            assert single_z is not None
            assert scan_cal.random is not None
            loo = leave_one_out(scan_cal, cfg)
            assert loo is not None
            loo_z[:, k], loo_nees[:, k] = loo.z, loo.nees
            fit = spatial.alpha_fit_update(fit, spatial.pair_samples(scan_cal.random))
            alone = []
            for j, ref in enumerate(one):
                singles[j], single = _single(singles[j], ref, t, z_raw[:, k], scan_sigma, cfg)
                single_z[j, :, k] = single.z
                alone.append(single)
            pick = _nearest(z_raw[:, k], gps_xy[:, k])[None, ..., None]  # (1, runs, n, 1)
            for name, values in (("z", z_cor), ("variance", var_cor)):
                stacked = np.stack([getattr(c, name) for c in alone])  # (M, runs, n, 2)
                values[NEAREST][:, k] = np.take_along_axis(stacked, pick, 0)[0]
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
    xy = {"raw": polar_to_cartesian(z_raw[..., 0], z_raw[..., 1])}
    xy |= {name: polar_to_cartesian(z[..., 0], z[..., 1]) for name, z in z_cor.items()}
    xy |= {name: kf[name][..., tracking.POSITION] for name in kf}
    polar = {"raw": z_raw} | z_cor | {name: cartesian_to_polar(xy[name]) for name in kf}
    pos_cov = {
        "raw": polar_to_cartesian_covariance(z_raw[..., 0], z_raw[..., 1], raw_cov_polar[:, None])
    }
    pos_cov |= {
        name: polar_to_cartesian_covariance(
            z[..., 0], z[..., 1], diagonal_covariance(var_cor[name])
        )
        for name, z in z_cor.items()
    }
    pos_cov |= kf_pos_cov

    pos_err = {name: xy[name] - true_xy for name in xy}
    polar_err = {name: wrap_channels(polar[name] - true_polar) for name in xy}
    by_reference: dict[str, float] = {}
    loo_score = None
    alpha = None
    if many:
        assert single_z is not None
        by_reference = {
            scenario.targets[i].id: float(
                rmse(polar_to_cartesian(single_z[j, ..., 0], single_z[j, ..., 1]) - true_xy)
            )
            for j, i in enumerate(refs)
        }
        loo_xy = polar_to_cartesian(loo_z[..., 0], loo_z[..., 1])
        loo_err = loo_xy - gps_xy
        loo_score = LeaveOneOutScore(
            rmse_position_m_vs_gps=float(rmse(loo_err)),
            rmse_position_m_vs_truth=float(rmse(loo_xy - (m.truth[None, :, refs, :2] - site))),
            nees=float(np.mean(loo_nees)),
            per_step=rmse(loo_err, axis=(0, 2)),
        )
        alpha = spatial.alpha_estimate(fit)
    return Result(
        scenario=scenario,
        rmse_position_m={name: float(rmse(e)) for name, e in pos_err.items()},
        rmse_range_m={name: float(rmse(e[..., 0], vector=False)) for name, e in polar_err.items()},
        rmse_bearing_rad={
            name: float(rmse(e[..., 1], vector=False)) for name, e in polar_err.items()
        },
        nees={name: float(np.mean(nees(pos_err[name], pos_cov[name]))) for name in xy},
        per_step={name: rmse(e, axis=(0, 2)) for name, e in pos_err.items()},
        t_s=m.t_s,
        single_rmse_position_m=by_reference,
        leave_one_out=loo_score,
        alpha=alpha,
    )


def _single(
    state: SensorState[object],
    reference: Reference,
    t_s: float,
    z: Array,
    sigma: Array,
    cfg: TransferConfig[object],
) -> tuple[SensorState[object], Correction]:
    """The one-reference correction: `reference` alone calibrates its own state and corrects z."""
    state, scan_cal = calibrate(state, stack_references([reference]), t_s, cfg)
    return state, apply(scan_cal, z, sigma, cfg)


def _nearest(z: Array, gps_m: Array) -> NDArray[np.intp]:
    """Index (*B, N) of the reference (gps_m (*B, M, 2)) nearest to each plot z (*B, N, 2)."""
    xy = polar_to_cartesian(z[..., 0], z[..., 1])
    return np.argmin(np.linalg.norm(xy[..., :, None, :] - gps_m[..., None, :, :], axis=-1), axis=-1)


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
