"""The correction's wire messages: plots in as arrays, corrections out as `CorrectedPlot`, a
sensor's state as `BiasState`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import TypeAdapter

from errxfer.schemas.messages import (
    Alpha,
    BiasParameter,
    BiasState,
    CorrectedPlot,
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


CORRECTED_PLOTS = TypeAdapter(list[CorrectedPlot])


def corrected_plots(
    plots: Sequence[RadarPlot], corr: Correction, reference_ids: Sequence[str | None]
) -> list[CorrectedPlot]:
    """The wire messages of a scan's corrections, validated as they are built: the guard against
    a bad number (a list validated in one call is faster than one model at a time, which is
    faster than `model_construct`)."""
    z = corr.z.copy()
    z[:, 0] = np.maximum(z[:, 0], 0.0)
    zl, vl, sl, rl = (
        z.tolist(),
        corr.variance.tolist(),
        corr.systematic.tolist(),
        corr.random.tolist(),
    )
    rhol = corr.rho.tolist()
    tau = float(corr.time_offset_s)
    three = z.shape[-1] == 3
    out: list[dict[str, Any]] = []
    for i, p in enumerate(plots):
        rho = [None if r != r else r for r in rhol[i]]  # NaN: no ρ was used
        v = vl[i]
        extra: dict[str, Any] = {}
        if three:
            covariance: Any = ((v[0], 0.0, 0.0), (0.0, v[1], 0.0), (0.0, 0.0, v[2]))
            extra = {
                "elevation_rad": zl[i][2],
                "systematic_elevation_rad": sl[i][2],
                "random_elevation_rad": rl[i][2],
                "rho_elevation": rho[2],
            }
        else:
            covariance = ((v[0], 0.0), (0.0, v[1]))
        out.append(
            {
                "sensor_id": p.sensor_id,
                "scan": p.scan,
                "plot_id": p.plot_id,
                "t_s": p.t_s - tau,
                "target_id": p.target_id,
                "range_m": zl[i][0],
                "bearing_rad": zl[i][1],
                "covariance": covariance,
                "systematic_range_m": sl[i][0],
                "systematic_bearing_rad": sl[i][1],
                "systematic_time_s": tau,
                "random_range_m": rl[i][0],
                "random_bearing_rad": rl[i][1],
                "rho_range": rho[0],
                "rho_bearing": rho[1],
                "reference_target_id": reference_ids[i],
                "altitude_m": p.altitude_m,
                "status": corr.status.value,
                "reason": corr.reason,
                **extra,
            }
        )
    return CORRECTED_PLOTS.validate_python(out)  # one call for the scan


def plot_arrays(plots: Sequence[RadarPlot], channels: int) -> tuple[np.ndarray, np.ndarray]:
    """z and sigma (N, channels) of plots, built from plain lists (one array each)."""
    z: list[list[Any]]
    sigma: list[list[Any]]
    if channels == 2:
        z = [[p.range_m, p.bearing_rad] for p in plots]
        sigma = [[p.sigma_range_m, p.sigma_bearing_rad] for p in plots]
    else:
        z = [[p.range_m, p.bearing_rad, p.elevation_rad] for p in plots]
        sigma = [[p.sigma_range_m, p.sigma_bearing_rad, p.sigma_elevation_rad] for p in plots]
    return np.array(z, dtype=np.float64), np.array(sigma, dtype=np.float64)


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
