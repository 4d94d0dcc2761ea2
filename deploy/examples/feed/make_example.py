"""Write radar.csv and gps.csv, a field-like feed, from scenario.json beside this file.

    python deploy/examples/feed/make_example.py

A 3-D radar KEF at 63.985 N 22.605 W (50 m up), azimuth clockwise from north in degrees and
elevation in degrees, a new scan every 4 s; the reference TFI101's GPS in WGS-84 at 1 Hz. The
radar's biases (120 m in range, 0.004 rad in azimuth, -0.002 rad in elevation) are the
scenario's: `errxfer import` + `errxfer replay` into `errxfer correct` should find them.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

from errxfer.schemas import GpsFix, RadarPlot, Scenario  # noqa: E402
from errxfer.services.core.frames import AzimuthConvention, from_bearing  # noqa: E402
from errxfer.services.recording.csvimport import GPS_COLUMNS, RADAR_COLUMNS  # noqa: E402
from errxfer.services.simulator.feed import feed  # noqa: E402

# the importer's columns, less those it can derive (scan, plot_id) or this feed does not use
RADAR = tuple(c for c in RADAR_COLUMNS if c not in ("scan", "plot_id", "altitude_m"))
GPS = tuple(c for c in GPS_COLUMNS if c not in ("x_m", "y_m", "z_m", "sigma_z_m"))


def main(out: Path = HERE) -> None:
    scenario = Scenario.load(HERE / "scenario.json")
    messages = feed(scenario, seed=11)
    deg = AzimuthConvention.NORTH_CW_DEG
    with (out / "radar.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(RADAR)
        for m in messages:
            if isinstance(m, RadarPlot):
                assert m.elevation_rad is not None
                assert m.sigma_elevation_rad is not None
                w.writerow(
                    [
                        f"{m.t_s:.3f}",
                        m.sensor_id,
                        f"{m.range_m:.2f}",
                        f"{float(from_bearing(m.bearing_rad, deg)):.5f}",
                        f"{math.degrees(m.elevation_rad):.5f}",
                        m.target_id or "",
                        m.sigma_range_m,
                        f"{math.degrees(m.sigma_bearing_rad):.5f}",
                        f"{math.degrees(m.sigma_elevation_rad):.5f}",
                    ]
                )
    with (out / "gps.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(GPS)
        for m in messages:
            if isinstance(m, GpsFix):
                w.writerow(
                    [
                        f"{m.t_s:.3f}",
                        m.target_id,
                        f"{m.lat_deg:.9f}",
                        f"{m.lon_deg:.9f}",
                        f"{m.alt_m:.3f}",
                        m.sigma_m,
                    ]
                )


if __name__ == "__main__":
    main()
