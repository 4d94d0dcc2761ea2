"""The correction's wire messages: plots in as arrays, corrections out as columns
(`CorrectedScanColumns`: one CorrectedPlot per row), a sensor's state as `BiasState`, its
leave-one-out quality as `Quality`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from errxfer.schemas.columns import Columns, CorrectedScanColumns
from errxfer.schemas.messages import (
    Alpha,
    BiasParameter,
    BiasState,
    Quality,
    RadarPlot,
)
from errxfer.services.core import quality
from errxfer.services.core.correction import Correction
from errxfer.services.core.frames import offset_from_bearing
from errxfer.services.core.geometry import per_channel
from errxfer.services.core.spatial import alpha_estimate

if TYPE_CHECKING:
    from errxfer.services.correction.engine import EngineConfig
    from errxfer.services.correction.scans import SensorRecord


def corrected(plots: Columns, corr: Correction, reference_ids: Sequence[str | None]) -> Columns:
    """The wire columns (`CorrectedScanColumns`) of a batch's corrections, eq. (13), with the
    diagonal covariance (row-major), each row naming its reference (`reference_ids`, by row),
    checked as the per-plot model would check each (`Columns.checked`, its fused block check:
    the guard against a bad number; a row that fails raises, and the engine contains its
    scan)."""
    n, channels = corr.z.shape
    z = corr.z.copy()
    z[:, 0] = np.maximum(z[:, 0], 0.0)
    cov = np.zeros((n, channels * channels))
    cov[:, :: channels + 1] = corr.variance
    tau = float(corr.time_offset_s)
    names = ("range", "bearing", "elevation")[:channels]
    data: dict[str, np.ndarray] = {
        "plot_id": plots.data["plot_id"],
        "t_s": plots.data["t_s"] - tau,
        "target_id": plots.column("target_id"),
        "covariance": cov,
        "systematic_time_s": np.full(n, tau),
        "reference_target_id": np.array(reference_ids, dtype=object),
        "status": np.full(n, corr.status.value, dtype=object),
        "reason": np.full(n, corr.reason, dtype=object),
    }
    altitude = plots.data.get("altitude_m")
    if altitude is not None:
        data["altitude_m"] = altitude
    for i, name in enumerate(names):
        unit = "m" if i == 0 else "rad"
        data[f"{name}_{unit}"] = z[:, i]
        data[f"systematic_{name}_{unit}"] = corr.systematic[:, i]
        data[f"random_{name}_{unit}"] = corr.random[:, i]
        data[f"rho_{name}"] = corr.rho[:, i]
    nulls = {f"rho_{name}": np.isnan(corr.rho[:, i]) for i, name in enumerate(names)}
    if altitude is not None:
        nulls["altitude_m"] = np.isnan(altitude)  # NaN: none given
    out = Columns.checked(CorrectedScanColumns, plots.sensor_id, plots.scan, data, nulls)
    if out.refused:
        first = out.refused[0]
        raise ValueError(f"corrected plot {first.plot_id}: {first.reason}: {first.detail}")
    return out


Z = {2: ("range_m", "bearing_rad"), 3: ("range_m", "bearing_rad", "elevation_rad")}
SIGMA = {n: tuple(f"sigma_{name}" for name in names) for n, names in Z.items()}


def plot_arrays(
    plots: Columns | Sequence[RadarPlot], channels: int
) -> tuple[np.ndarray, np.ndarray]:
    """z and sigma (N, channels) of a batch of plots (or of plots, e.g. a reference's)."""
    if not isinstance(plots, Columns):
        z = [[getattr(p, name) for name in Z[channels]] for p in plots]
        sigma = [[getattr(p, name) for name in SIGMA[channels]] for p in plots]
        return np.array(z, dtype=np.float64), np.array(sigma, dtype=np.float64)
    d = plots.data
    return (
        np.column_stack([d[name] for name in Z[channels]]),
        np.column_stack([d[name] for name in SIGMA[channels]]),
    )


def bias_state(rec: SensorRecord, config: EngineConfig, stale: bool) -> BiasState:
    """A sensor's state as its wire message (the queryable's answer); the parameters of a bias
    model each, with the offsets in the message's own fields."""
    sensor_id = rec.sensor_id
    cal = config.transfer.calibrator
    est, var = cal.offsets(rec.state.calibration)
    known = cal.count(rec.state.calibration) > 0
    parameters = {
        name: BiasParameter(value=p.value, variance=p.variance, observable=p.observable)
        for name, p in cal.parameters_state(rec.state.calibration).items()
    } or None
    convention = config.convention(sensor_id)
    alpha = alpha_state(rec, config)
    return BiasState(
        sensor_id=sensor_id,
        calibrator=cal.kind,
        azimuth_convention=convention.value,
        azimuth_offset=float(offset_from_bearing(est[1], convention)),
        sigma_azimuth_offset=(
            float(abs(offset_from_bearing(np.sqrt(var[1]), convention))) if known else None
        ),
        reference_target_id=rec.last_reference,
        range_m=float(est[0]),
        bearing_rad=float(est[1]),
        variance_range_m2=float(var[0]) if known else None,
        variance_bearing_rad2=float(var[1]) if known else None,
        elevation_rad=float(est[2]) if rec.channels == 3 and len(est) > 2 else None,
        variance_elevation_rad2=(
            float(var[2]) if known and rec.channels == 3 and len(var) > 2 else None
        ),
        samples=cal.count(rec.state.calibration),
        last_update_t_s=rec.state.last_update_s,
        counters=dict(rec.counters),
        stale=stale,
        last_plot_recv_s=rec.last_plot_recv_s,
        parameters=parameters,
        references=list(rec.references),
        dropped=dict(rec.dropped),
        alpha=alpha,
        quality=rec.quality,
    )


def alpha_state(rec: SensorRecord, config: EngineConfig) -> Alpha | None:
    """α of eq. (1) the sensor's scans use: configured; or to be fitted (`fit_alpha`): the
    configured start (α, or none for a fixed ρ) until the fit gives one, then the fit with its
    sd (none where the data bound it from one side only); None for a fixed ρ not fitted."""
    configured = config.transfer.alpha_per_m
    n = rec.channels
    if rec.alpha_fit is None and configured is None:
        return None
    start = [None] * n if configured is None else per_channel(configured, n).tolist()
    if rec.alpha_fit is None:
        return Alpha(source="configured", **_alpha_fields(start, [None] * n))
    est = alpha_estimate(rec.alpha_fit)
    if not np.all(np.isfinite(est.alpha_per_m)):
        return Alpha(source="initial", pairs=est.pairs, **_alpha_fields(start, [None] * n))
    sd = [v if np.isfinite(v) else None for v in est.sd_per_m.tolist()]
    return Alpha(source="fitted", pairs=est.pairs, **_alpha_fields(est.alpha_per_m.tolist(), sd))


def _alpha_fields(alpha: Sequence[float | None], sd: Sequence[float | None]) -> dict[str, Any]:
    three = len(alpha) == 3
    return {
        "range_per_m": alpha[0],
        "bearing_per_m": alpha[1],
        "elevation_per_m": alpha[2] if three else None,
        "sd_range_per_m": sd[0],
        "sd_bearing_per_m": sd[1],
        "sd_elevation_per_m": sd[2] if three else None,
    }


def quality_message(
    sensor_id: str, references: Sequence[str], q: quality.Quality, window_scans: int
) -> Quality:
    """The core's leave-one-out quality as its wire message."""
    rmse = q.rmse.tolist()
    return Quality(
        sensor_id=sensor_id,
        t_s=q.t_s,
        references=list(references),
        window_scans=window_scans,
        samples=q.samples,
        dof=len(rmse),
        rmse_range_m=rmse[0],
        rmse_bearing_rad=rmse[1],
        rmse_elevation_rad=rmse[2] if len(rmse) > 2 else None,
        rmse_position_m=q.rmse_position_m,
        nees=q.nees,
        nees_low=q.band[0],
        nees_high=q.band[1],
        alarm=q.alarm,
        reason=q.reason,
    )
