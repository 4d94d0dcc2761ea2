"""`errxfer import`: radar plots and GPS fixes from CSV files, as a recording to replay.

Radar CSV, one plot a row. Columns (these names by default; `--column NAME=HEADER` renames in
the radar and the GPS files alike, `--radar-column` and `--gps-column` in one kind only):

    time_s          plot time, s, on the common clock (Unix time, or seconds from a start)
    sensor          sensor id (or `--sensor` for a file of one sensor)
    range_m         slant range, m
    azimuth         in the sensor's convention (`--azimuth [SENSOR=]CONVENTION`): east_ccw_rad
                    (the bus's, the default), east_ccw_deg, north_cw_rad or north_cw_deg
    elevation       optional (3-D radars), in the convention's unit
    target          optional target label
    scan            optional; without it a new scan starts every `--scan-period` s from the
                    sensor's first plot
    plot_id         optional; without it plots are numbered within their scan
    sigma_range_m   optional, else `--sigma-range`
    sigma_azimuth   optional, in the convention's unit, else `--sigma-azimuth`
    sigma_elevation optional, likewise, else `--sigma-elevation`
    altitude_m      optional: the target's reported altitude (SSR Mode C), m, for the ground
                    position of a 2-D radar's slant range

GPS CSV, one fix a row: `time_s`, `target` (or `--target`), and either `lat_deg`, `lon_deg`,
`alt_m` (WGS-84) or `x_m`, `y_m` and optionally `z_m` (the common frame); `sigma_m` (else
`--gps-sigma`) and optionally `sigma_z_m`.

Azimuths are converted here, at the edge: the bus, and the core, keep one convention. Every row
becomes a validated RadarPlot or GpsFix; a row that does not is reported with its file and line
and left out, and the rest are kept. The output is a recording (`services.recording.format`)
stamped with the data times, in time order (GPS first at equal times).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.services.core.frames import AzimuthConvention, sigma_to_rad, to_bearing
from errxfer.services.recording.format import Record

RADAR_COLUMNS = (
    "time_s",
    "sensor",
    "range_m",
    "azimuth",
    "elevation",
    "target",
    "scan",
    "plot_id",
    "sigma_range_m",
    "sigma_azimuth",
    "sigma_elevation",
    "altitude_m",
)
GPS_COLUMNS = (
    "time_s",
    "target",
    "lat_deg",
    "lon_deg",
    "alt_m",
    "x_m",
    "y_m",
    "z_m",
    "sigma_m",
    "sigma_z_m",
)


@dataclass(frozen=True)
class CsvMapping:
    """How the files are laid out: column names, per-sensor azimuth conventions, defaults."""

    radar_columns: Mapping[str, str] = field(default_factory=dict)  # name -> the radar's header
    gps_columns: Mapping[str, str] = field(default_factory=dict)  # name -> the GPS files' header
    azimuth: Mapping[str, AzimuthConvention] = field(default_factory=dict)  # sensor -> convention
    default_azimuth: AzimuthConvention = AzimuthConvention.EAST_CCW_RAD
    sensor: str | None = None
    target: str | None = None
    scan_period_s: float | None = None
    sigma_range_m: float | None = None
    sigma_azimuth: float | None = None
    sigma_elevation: float | None = None
    gps_sigma_m: float | None = None

    def __post_init__(self) -> None:
        for kind, columns, known in (
            ("radar", self.radar_columns, RADAR_COLUMNS),
            ("GPS", self.gps_columns, GPS_COLUMNS),
        ):
            unknown = set(columns) - set(known)
            if unknown:
                raise ValueError(f"no such {kind} column to rename: {sorted(unknown)}")

    def convention(self, sensor: str) -> AzimuthConvention:
        return self.azimuth.get(sensor, self.default_azimuth)


def column_maps(
    both: Mapping[str, str], radar: Mapping[str, str], gps: Mapping[str, str]
) -> tuple[dict[str, str], dict[str, str]]:
    """The radar files' and the GPS files' renames: those for both kinds (each applied where the
    kind has the column), overridden by each kind's own."""
    unknown = set(both) - set(RADAR_COLUMNS) - set(GPS_COLUMNS)
    if unknown:
        raise ValueError(f"no such column to rename: {sorted(unknown)}")
    return (
        {k: v for k, v in both.items() if k in RADAR_COLUMNS} | dict(radar),
        {k: v for k, v in both.items() if k in GPS_COLUMNS} | dict(gps),
    )


class RowError(ValueError):
    pass


def _get(row: Mapping[str, str], columns: Mapping[str, str], name: str) -> str | None:
    value = row.get(columns.get(name, name))
    return None if value is None or value.strip() == "" else value.strip()


def _number(
    row: Mapping[str, str], columns: Mapping[str, str], name: str, default: float | None = None
) -> float:
    text = _get(row, columns, name)
    if text is None:
        if default is None:
            raise RowError(f"no {columns.get(name, name)!r}")
        return default
    try:
        value = float(text)
    except ValueError:
        raise RowError(f"{columns.get(name, name)!r} is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise RowError(f"{columns.get(name, name)!r} is not finite: {text!r}")
    return value


def radar_plots(
    rows: Iterable[tuple[str, Mapping[str, str]]], mapping: CsvMapping
) -> tuple[list[RadarPlot], list[str]]:
    """Plots from (where, row) pairs, and the rows refused, each with where and why."""
    plots: list[RadarPlot] = []
    errors: list[str] = []
    first_t: dict[str, float] = {}
    numbered: dict[tuple[str, int], int] = {}
    cols = mapping.radar_columns
    for where, row in rows:
        try:
            sensor = _get(row, cols, "sensor") or mapping.sensor
            if sensor is None:
                raise RowError("no sensor (a `sensor` column, or --sensor)")
            conv = mapping.convention(sensor)
            t = _number(row, cols, "time_s")
            scan_text = _get(row, cols, "scan")
            if scan_text is not None:
                scan = int(_number(row, cols, "scan"))
            elif mapping.scan_period_s is not None:
                t0 = first_t.setdefault(sensor, t)
                scan = math.floor((t - t0) / mapping.scan_period_s + 1e-9)
            else:
                raise RowError("no scan (a `scan` column, or --scan-period)")
            plot_id = _get(row, cols, "plot_id")
            number = numbered.get((sensor, scan), 0)
            numbered[(sensor, scan)] = number + 1
            elevation = _get(row, cols, "elevation")
            angle = math.radians if conv.degrees else float
            fields = {
                "sensor_id": sensor,
                "scan": scan,
                "plot_id": number if plot_id is None else int(_number(row, cols, "plot_id")),
                "t_s": t,
                "target_id": _get(row, cols, "target"),
                "range_m": _number(row, cols, "range_m"),
                "bearing_rad": float(to_bearing(_number(row, cols, "azimuth"), conv)),
                "sigma_range_m": _number(row, cols, "sigma_range_m", mapping.sigma_range_m),
                "sigma_bearing_rad": float(
                    sigma_to_rad(_number(row, cols, "sigma_azimuth", mapping.sigma_azimuth), conv)
                ),
            }
            if _get(row, cols, "altitude_m") is not None:
                fields["altitude_m"] = _number(row, cols, "altitude_m")
            if elevation is not None:
                fields["elevation_rad"] = angle(_number(row, cols, "elevation"))
                fields["sigma_elevation_rad"] = angle(
                    _number(row, cols, "sigma_elevation", mapping.sigma_elevation)
                )
            plots.append(RadarPlot.model_validate(fields))
        except (RowError, ValidationError) as exc:
            errors.append(f"{where}: {_why(exc)}")
    return plots, errors


def gps_fixes(
    rows: Iterable[tuple[str, Mapping[str, str]]], mapping: CsvMapping
) -> tuple[list[GpsFix], list[str]]:
    fixes: list[GpsFix] = []
    errors: list[str] = []
    cols = mapping.gps_columns
    for where, row in rows:
        try:
            target = _get(row, cols, "target") or mapping.target
            if target is None:
                raise RowError("no target (a `target` column, or --target)")
            fields: dict[str, object] = {
                "target_id": target,
                "t_s": _number(row, cols, "time_s"),
                "sigma_m": _number(row, cols, "sigma_m", mapping.gps_sigma_m),
            }
            geodetic = _get(row, cols, "lat_deg") is not None
            names: tuple[str, ...] = ("lat_deg", "lon_deg", "alt_m") if geodetic else ("x_m", "y_m")
            for name in (*names, "z_m", "sigma_z_m"):
                if name in names or _get(row, cols, name) is not None:
                    fields[name] = _number(row, cols, name)
            fixes.append(GpsFix.model_validate(fields))
        except (RowError, ValidationError) as exc:
            errors.append(f"{where}: {_why(exc)}")
    return fixes, errors


def _why(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "row"
        return f"{loc}: {first['msg']}"
    return str(exc)


def read_rows(path: Path) -> list[tuple[str, dict[str, str]]]:
    """(file:line, row) of a CSV file with a header line."""
    with path.open(newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        return [(f"{path}:{reader.line_num}", row) for row in reader]


def records(radar: list[RadarPlot], gps: list[GpsFix], keys: Keys) -> list[Record]:
    """The messages as a recording, stamped with their data times, in time order."""
    out = [
        (f.t_s, 0, i, Record(f.t_s, keys.gps(f.target_id), codec.encoding(GpsFix), codec.encode(f)))
        for i, f in enumerate(gps)
    ] + [
        (
            p.t_s,
            1,
            i,
            Record(p.t_s, keys.radar(p.sensor_id), codec.encoding(RadarPlot), codec.encode(p)),
        )
        for i, p in enumerate(radar)
    ]
    out.sort(key=lambda e: e[:3])
    return [e[3] for e in out]
