"""The correction's wire messages: plots in as arrays, corrections out as columns
(`CorrectedScanColumns`: one CorrectedPlot per row), a sensor's state as `BiasState`, its
leave-one-out quality as `Quality`."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np

from errxfer.schemas.columns import Columns, CorrectedScanColumns, constant, spec, stack_rows
from errxfer.schemas.messages import (
    Alpha,
    AltitudeOffset,
    BiasParameter,
    BiasState,
    CorrectedPlot,
    Quality,
    RadarPlot,
)
from errxfer.services.core import quality
from errxfer.services.core.altitude import AltitudeModel, AltitudeState, altitude_at
from errxfer.services.core.correction import Correction
from errxfer.services.core.frames import offset_from_bearing
from errxfer.services.core.geometry import per_channel
from errxfer.services.core.spatial import alpha_estimate

if TYPE_CHECKING:
    from errxfer.services.correction.engine import EngineConfig
    from errxfer.services.correction.scans import SensorRecord


def corrected(
    plots: Columns,
    corr: Correction,
    references: Sequence[str | None],
    nearest: np.ndarray | None = None,
    heights: tuple[AltitudeState, AltitudeModel] | None = None,
) -> Columns:
    """The wire columns (`CorrectedScanColumns`) of a batch's corrections, eq. (13), with the
    diagonal covariance (row-major), each row naming its reference, `references[nearest[row]]`
    (`references[0]` for every row without `nearest`), a Mode C report as a height by the
    radar's offset and its model, `heights` (`altitude_at`, with its sigma; `corrected`),
    else as it came (`reported`); checked as the per-plot model would
    check each (`Columns.checked`: the guard against a bad number; a row that fails raises, and
    the engine contains its scan). The float columns are written once, into the block that the
    check judges (`_layout`), each column a view of its rows."""
    n, channels = corr.z.shape
    altitude = plots.data.get("altitude_m")
    at = _layout(channels, altitude is not None)
    tau = float(corr.time_offset_s)
    block = np.zeros((at.rows, n))  # (the covariance off its diagonal)
    np.subtract(plots.data["t_s"], corr.time_offset_s, out=block[at.t])  # (0-d: no float's cost)
    block[at.z] = corr.z.T
    for k, low, high in _closed_bounds(channels):  # a range is never negative, ...
        row = block[at.z.start + k]
        if n and not (low <= row.min() and row.max() <= high):  # (rare: asked first, cheaper)
            np.clip(row, low, high, out=row, where=np.isfinite(row))  # (a bad number: refused)
    source = None
    if altitude is not None:
        given = ~np.isnan(altitude)
        if heights is None:
            block[at.altitude.start] = altitude
            block[at.altitude.start + 1] = np.nan
            source = "reported"
        else:
            height, var = altitude_at(*heights, altitude)
            block[at.altitude.start], block[at.altitude.start + 1] = height, np.sqrt(var)
            source = "corrected"
    block[at.covariance][:: channels + 1] = corr.variance.T
    block[at.systematic] = corr.systematic.T
    block[at.tau] = tau
    block[at.random] = corr.random.T
    rho = block[at.rho]
    rho[:] = corr.rho.T
    data = {name: block[row] for name, row in at.rows_of}  # views (an index: cheaper)
    data["covariance"] = block[at.covariance].T
    data["plot_id"] = plots.data["plot_id"]
    data["target_id"] = plots.column("target_id")
    data["reference_target_id"] = (
        constant(n, references[0]) if nearest is None else np.array(references, object)[nearest]
    )
    data["status"] = constant(n, corr.status.value)
    if source is not None:
        labels = np.array([None, source], dtype=object)
        data["altitude_source"] = constant(n, source) if given.all() else labels[given.astype(int)]
    data["reason"] = constant(n, corr.reason)
    no_rho = np.isnan(rho)  # rho: none without ε₂
    nulls = dict(zip(at.rho_names, no_rho, strict=True)) if np.count_nonzero(no_rho) else {}
    if altitude is not None:
        nulls["altitude_m"] = nulls["altitude_source"] = ~given  # NaN: none given
        nulls["sigma_altitude_m"] = ~given if source == "corrected" else np.ones(n, bool)
    out = Columns.checked(
        CorrectedScanColumns, plots.sensor_id, plots.scan, data, nulls, block=block, valid=_VALID
    )
    if out.refused:
        first = out.refused[0]
        raise ValueError(f"corrected plot {first.plot_id}: {first.reason}: {first.detail}")
    return out


_VALID = frozenset(("plot_id", "target_id", "status"))
"""The columns `corrected` takes from the checked plots as they are, and the status, a
`Status` (each one a `PlotStatus`: tests/unit/test_wire.py): not judged again."""


@dataclass(frozen=True)
class _Layout:
    """Where a batch's corrections lie in the block of its float columns, stacked as
    `Columns.checked` stacks them (`stack_rows`: the model's order, a row per column, the
    covariance's c² entries a row each): t_s, z (c), the altitude, the covariance, systematic
    (c), systematic_time_s, random (c), rho (c); the name and row of each but the
    covariance's, and the names of rho's."""

    rows: int
    rows_of: tuple[tuple[str, int], ...]
    rho_names: tuple[str, ...]
    t: int
    z: slice
    altitude: slice
    covariance: slice
    systematic: slice
    tau: int
    random: slice
    rho: slice


@cache
def _layout(channels: int, altitude: bool) -> _Layout:
    names = [name for name, _ in _CHANNELS[:channels]]
    z = [f"{name}_{unit}" for name, unit in _CHANNELS[:channels]]
    groups: dict[str, list[str]] = {
        "t": ["t_s"],
        "z": z,
        "altitude": ["altitude_m", "sigma_altitude_m"] if altitude else [],
        "covariance": ["covariance"],
        "systematic": [f"systematic_{k}" for k in z],
        "tau": ["systematic_time_s"],
        "random": [f"random_{k}" for k in z],
        "rho": [f"rho_{k}" for k in names],
    }
    widths = {
        k: channels * channels if k == "covariance" else 1 for g in groups.values() for k in g
    }
    rows = stack_rows(CorrectedScanColumns, widths)
    at: dict[str, Any] = {}
    for group, columns in groups.items():
        whole = slice(rows[columns[0]][0], rows[columns[-1]][1]) if columns else slice(0, 0)
        assert whole.stop - whole.start == sum(widths[k] for k in columns), group  # one run
        at[group] = whole.start if group in ("t", "tau") else whole
    one = tuple((k, start) for k, (start, _) in rows.items() if k != "covariance")
    rows_in_all = max(stop for _, stop in rows.values())
    return _Layout(rows=rows_in_all, rows_of=one, rho_names=tuple(groups["rho"]), **at)


_CHANNELS = (("range", "m"), ("bearing", "rad"), ("elevation", "rad"))


@cache
def _closed_bounds(channels: int) -> tuple[tuple[int, float, float], ...]:
    """(channel, low, high) of each measurement channel whose CorrectedPlot field is a closed
    interval: range in [0, 1e8] m, elevation in [-π/2, π/2] (the bearing is wrapped into (-π, π]
    by the core). z = z_raw - systematic - random leaves it for a plot nearer than the range bias
    or nearer the zenith than the elevation bias; the nearest value the field holds is the
    corrected one there (its error is less than the part subtracted, so within the plot's
    uncertainty), and the wire's check passes: else the plot failed it and took its scan along."""
    fields = {c.name: c for c in spec(CorrectedPlot)}
    out = []
    for k, name in enumerate(Z[channels]):
        c = fields[name]
        if (c.gt, c.lt) == (-math.inf, math.inf) and math.isfinite(c.ge) and math.isfinite(c.le):
            out.append((k, c.ge, c.le))
    return tuple(out)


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
    return _stacked(d, Z[channels]), _stacked(d, SIGMA[channels])


def _stacked(data: Mapping[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray:
    """The columns `names` side by side (N, len(names)), C order (`np.column_stack`'s, for
    less: written column by column)."""
    out = np.empty((len(data["plot_id"]), len(names)))
    for k, name in enumerate(names):
        out[:, k] = data[name]
    return out


def bias_state(
    rec: SensorRecord, config: EngineConfig, stale: bool, altitude: AltitudeState | None = None
) -> BiasState:
    """A sensor's state as its wire message (the queryable's answer); the parameters of a bias
    model each, with the offsets in the message's own fields, and its Mode C offset in use."""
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
        noise=dict(rec.noise),
        alpha=alpha,
        quality=rec.quality,
        altitude=altitude_offset(altitude),
    )


def altitude_offset(state: AltitudeState | None) -> AltitudeOffset | None:
    """A radar's Mode C offset as its wire message (None before its first sample)."""
    if state is None:
        return None
    p = state.p.tolist()
    return AltitudeOffset(
        offset_m=float(state.x[0]),
        slope=float(state.x[1]),
        covariance=((p[0][0], p[0][1]), (p[1][0], p[1][1])),
        samples=state.samples,
        t_s=state.t_s if state.samples else None,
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
