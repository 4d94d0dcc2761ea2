"""Recordings: `record` (the bus to a file), `replay` (a file to the bus), `import` (CSV files
to a recording)."""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from errxfer.services.cli.bus import (
    add_bus_arguments,
    add_metrics_arguments,
    add_wait_for_argument,
    bus_settings,
)
from errxfer.services.cli.options import UsageError, bounded, command, pairs


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "record",
        "write everything on the bus to a file, one sample a line",
        [
            "errxfer record bus.jsonl  # until Ctrl-C",
            "errxfer record bus.jsonl --duration 60  # one minute",
            "errxfer record bus.jsonl --count 1000",
        ],
    )
    p.set_defaults(run=run_record)
    p.add_argument("file", type=Path, metavar="FILE", help="the recording (JSON lines)")
    p.add_argument("--count", type=bounded(int, ge=1), metavar="N", help="stop after N samples")
    p.add_argument(
        "--duration", type=bounded(float, gt=0), metavar="S", help="stop after S seconds"
    )
    add_bus_arguments(p)
    add_metrics_arguments(p)

    p = command(
        sub,
        "replay",
        "publish a recording with its timing, or faster",
        [
            "errxfer replay bus.jsonl  # the feeds (radar, GPS, truth) at their recorded pace",
            "errxfer replay bus.jsonl --fast --wait-for correction",
            "errxfer replay bus.jsonl --speed 10 --all  # every kind, ten times faster",
        ],
    )
    p.set_defaults(run=run_replay)
    p.add_argument("file", type=Path, metavar="FILE", help="a recording (record or import)")
    p.add_argument(
        "--speed",
        type=bounded(float, gt=0),
        default=1.0,
        metavar="F",
        help="F times the recorded pace",
    )
    p.add_argument("--fast", action="store_true", help="as fast as the bus takes it")
    p.add_argument(
        "--all", action="store_true", help="every kind, not only the feeds (radar, GPS, truth)"
    )
    add_wait_for_argument(p)
    add_bus_arguments(p)
    add_metrics_arguments(p)

    p = command(
        sub,
        "import",
        "radar plots and GPS fixes from CSV files, as a recording to replay",
        [
            "errxfer import --radar plots.csv --gps fixes.csv --out feed.jsonl",
            "errxfer import --radar r.csv --sensor R1 --azimuth north_cw_deg --out feed.jsonl",
            "errxfer import --gps g.csv --target T1 --column time_s=Time --out gps.jsonl",
        ],
        description=(
            "Radar plots and GPS fixes from CSV files, as a recording to replay (at least one"
            " --radar or --gps file). Columns are documented in services/recording/csvimport.py"
            " and the README; an example is deploy/examples/feed/."
        ),
    )
    p.set_defaults(run=run_import)
    p.add_argument(
        "--radar", type=Path, action="append", default=[], metavar="CSV", help="radar plots"
    )
    p.add_argument("--gps", type=Path, action="append", default=[], metavar="CSV", help="GPS fixes")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="the recording")
    p.add_argument("--sensor", help="sensor id of radar files without a sensor column")
    p.add_argument("--target", help="target id of GPS files without a target column")
    p.add_argument(
        "--azimuth",
        action="append",
        default=[],
        metavar="[SENSOR=]CONVENTION",
        help="east_ccw_rad (default), east_ccw_deg, north_cw_rad or north_cw_deg; per sensor",
    )
    p.add_argument("--scan-period", type=float, metavar="S", help="scans from plot times")
    p.add_argument("--sigma-range", type=float, metavar="M", help="default range sigma, m")
    p.add_argument("--sigma-azimuth", type=float, metavar="A", help="in the azimuth's unit")
    p.add_argument("--sigma-elevation", type=float, metavar="A", help="in the azimuth's unit")
    p.add_argument("--gps-sigma", type=float, metavar="M", help="default GPS sigma, m")
    p.add_argument(
        "--column",
        action="append",
        default=[],
        metavar="NAME=HEADER",
        help="the files' header for a column, radar and GPS alike (repeatable), e.g. time_s=Time",
    )
    p.add_argument(
        "--radar-column",
        action="append",
        default=[],
        metavar="NAME=HEADER",
        help="the radar files' header for a column (repeatable; over --column)",
    )
    p.add_argument(
        "--gps-column",
        action="append",
        default=[],
        metavar="NAME=HEADER",
        help="the GPS files' header for a column (repeatable; over --column)",
    )
    p.add_argument("--root", default="errxfer", help="root of the keys")


def run_record(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.recording.service import RecorderService

    stop = stop_on_signals()
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    with args.file.open("w", encoding="utf-8") as out:
        recorder = RecorderService(out, bus_settings(args), stop, args.count)
        recorder.run(stop)
    print(f"errxfer record: {recorder.written} samples to {args.file}", file=sys.stderr)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.recording.format import RecordingError
    from errxfer.services.recording.service import FEEDS, replay

    try:
        counts = replay(
            args.file,
            bus_settings(args),
            stop_on_signals(),
            None if args.fast else args.speed,
            None if args.all else FEEDS,
            tuple(args.wait_for),
        )
    except RecordingError as exc:
        print(f"errxfer replay: {exc}", file=sys.stderr)
        return 2
    print("errxfer replay: published " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0


def run_import(args: argparse.Namespace) -> int:
    from errxfer.schemas.keys import Keys
    from errxfer.services.core.frames import AzimuthConvention
    from errxfer.services.recording import csvimport, format

    if not args.radar and not args.gps:
        raise UsageError("import: give at least one --radar or --gps CSV file")
    try:
        per_sensor = dict(a.split("=", 1) for a in args.azimuth if "=" in a)
        default = [a for a in args.azimuth if "=" not in a]
        radar_columns, gps_columns = csvimport.column_maps(
            pairs(args.column, "--column", "NAME=HEADER") or {},
            pairs(args.radar_column, "--radar-column", "NAME=HEADER") or {},
            pairs(args.gps_column, "--gps-column", "NAME=HEADER") or {},
        )
        mapping = csvimport.CsvMapping(
            radar_columns=radar_columns,
            gps_columns=gps_columns,
            azimuth={k: AzimuthConvention(v) for k, v in per_sensor.items()},
            default_azimuth=AzimuthConvention(default[-1] if default else "east_ccw_rad"),
            sensor=args.sensor,
            target=args.target,
            scan_period_s=args.scan_period,
            sigma_range_m=args.sigma_range,
            sigma_azimuth=args.sigma_azimuth,
            sigma_elevation=args.sigma_elevation,
            gps_sigma_m=args.gps_sigma,
        )
    except ValueError as exc:
        print(f"errxfer import: {exc}", file=sys.stderr)
        return 2
    plots, errors = csvimport.radar_plots(
        [row for path in args.radar for row in csvimport.read_rows(path)], mapping
    )
    fixes, gps_errors = csvimport.gps_fixes(
        [row for path in args.gps for row in csvimport.read_rows(path)], mapping
    )
    for error in errors + gps_errors:
        print(f"errxfer import: skipped {error}", file=sys.stderr)
    with args.out.open("w", encoding="utf-8") as out:
        n = format.write(out, args.root, csvimport.records(plots, fixes, Keys(args.root)))
    skipped = len(errors) + len(gps_errors)
    print(
        f"errxfer import: {len(plots)} plots and {len(fixes)} GPS fixes ({n} samples) to "
        f"{args.out}; {skipped} rows skipped"
    )
    return 1 if skipped else 0
