"""The contract's least sigmas (`MIN_SIGMA_M`, `MIN_SIGMA_RAD`): a sigma below is `out_of_range`,
a plot alone in every scan form (one per message, row-wise, columnar JSON, Arrow), as each
decoder reads the same bounds from the one model; at the bound the calibration holds."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pyarrow as pa
import pytest

from errxfer.schemas import codec
from errxfer.schemas.codec import DecodeError
from errxfer.schemas.columns import (
    Columns,
    RadarScanColumns,
    decode_arrow,
    decode_json,
    decode_sample,
    encode_arrow,
    encode_json,
    of_rows,
)
from errxfer.schemas.messages import MIN_SIGMA_M, MIN_SIGMA_RAD, GpsFix, RadarPlot, RadarScan
from errxfer.schemas.scenario import Scenario
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.offline import take

PLOT = RadarPlot(
    sensor_id="R1",
    scan=5,
    plot_id=0,
    t_s=100.0,
    range_m=20_000.0,
    bearing_rad=0.5,
    sigma_range_m=20.0,
    sigma_bearing_rad=2e-4,
    elevation_rad=0.1,
    sigma_elevation_rad=2e-4,
)
LEAST = {
    "sigma_range_m": MIN_SIGMA_M,
    "sigma_bearing_rad": MIN_SIGMA_RAD,
    "sigma_elevation_rad": MIN_SIGMA_RAD,
}
BELOW = (
    [(f, v * (1 - 1e-9)) for f, v in LEAST.items()]
    + [("sigma_range_m", 1e-9)]
    + [
        ("sigma_bearing_rad", 1e-15),
        ("sigma_elevation_rad", 0.0),
    ]
)


def _good() -> Columns:
    return of_rows(
        RadarScanColumns, "R1", 5, [PLOT.model_copy(update={"plot_id": i}) for i in range(4)]
    )


def _json(field: str, value: float) -> bytes:
    """A good columnar scan as JSON, its row 2's `field` then set to `value` (the feed's fault)."""
    doc = json.loads(encode_json(_good()))
    doc[field][2] = value
    return json.dumps(doc).encode()


def _arrow(field: str, value: float) -> bytes:
    """The same as an Arrow stream."""
    table = pa.ipc.open_stream(encode_arrow(_good())).read_all()
    i = table.schema.get_field_index(field)
    column = table.column(i).to_pylist()
    column[2] = value
    table = table.set_column(i, table.schema.field(i), pa.array(column, pa.float64()))
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def test_the_bounds_are_in_the_generated_schemas():
    schema = RadarPlot.model_json_schema()["properties"]
    assert schema["sigma_range_m"]["minimum"] == MIN_SIGMA_M == 1e-3
    assert schema["sigma_bearing_rad"]["minimum"] == MIN_SIGMA_RAD == 1e-6
    gps = GpsFix.model_json_schema()["properties"]
    assert gps["sigma_m"]["minimum"] == MIN_SIGMA_M
    assert gps["sigma_z_m"]["anyOf"][0]["minimum"] == MIN_SIGMA_M


@pytest.mark.parametrize(("field", "value"), BELOW)
def test_a_sigma_below_the_least_is_out_of_range_its_plot_alone(field, value):
    doc = json.loads(codec.encode(PLOT)) | {field: value}
    with pytest.raises(DecodeError) as refused:
        codec.decode(RadarPlot, json.dumps(doc).encode())
    assert refused.value.reason == "out_of_range"
    rows = json.loads(codec.encode(RadarScan(sensor_id="R1", scan=5, plots=[PLOT] * 1)))
    rows["plots"] = [
        json.loads(codec.encode(PLOT.model_copy(update={"plot_id": i}))) for i in range(4)
    ]
    rows["plots"][2][field] = value
    taken = decode_sample(RadarScan, json.dumps(rows).encode(), None)
    assert isinstance(taken, Columns)
    assert [(r.row, r.reason) for r in taken.refused] == [(2, "out_of_range")]
    for columns in (
        decode_json(RadarScanColumns, _json(field, value)),
        decode_arrow(RadarScanColumns, _arrow(field, value)),
    ):
        assert columns.data["plot_id"].tolist() == [0, 1, 3]
        assert [(r.row, r.reason) for r in columns.refused] == [(2, "out_of_range")]


@pytest.mark.parametrize("field", ["sigma_m", "sigma_z_m"])
def test_a_gps_sigma_below_the_least_is_out_of_range(field):
    fix = GpsFix(target_id="T1", t_s=100.0, x_m=1.0, y_m=2.0, z_m=3.0, sigma_m=MIN_SIGMA_M)
    doc = json.loads(codec.encode(fix))
    doc[field] = MIN_SIGMA_M  # the bound itself is taken
    assert codec.decode(GpsFix, json.dumps(doc).encode()).model_dump()[field] == MIN_SIGMA_M
    doc[field] = 1e-9
    with pytest.raises(DecodeError) as refused:
        codec.decode(GpsFix, json.dumps(doc).encode())
    assert refused.value.reason == "out_of_range"


def test_at_the_least_sigmas_the_bias_model_solves_for_a_long_run():
    """A radar and GPS at the bounds (1 mm, 1 µrad, GPS 1 mm), the bias model with its gain and
    clock offset declared, 400 scans at 2 km, 20 km and 150 km: the information reaches
    1e12 a scan and more (1/σ²), and every plot after the first is corrected, no scan fails.
    (Before the bounds a radar could declare 1e-9 m and 1e-15 rad: a singular solve, each
    reference plot `internal_error`.)"""
    for start in ([2000, 1000], [20000, 14500], [150000, 50000]):
        scenario = Scenario.model_validate(
            {
                "steps": 400,
                "calibrator": {"kind": "bias_model"},
                "targets": [
                    {"id": "T1", "reference": True, "start_m": start, "velocity_mps": [0, -200]},
                    {"id": "T2", "start_m": [start[0] + 1000, start[1]], "velocity_mps": [0, -200]},
                ],
                "sensors": [
                    {
                        "id": "R1",
                        "noise": {"sigma_range_m": MIN_SIGMA_M, "sigma_bearing_rad": MIN_SIGMA_RAD},
                        "bias": {"range_m": 80.0, "bearing_rad": 0.002},
                    }
                ],
                "gps": {"sigma_m": MIN_SIGMA_M},
                "feed": {"truth": False, "start_s": 1000.0},
            }
        )
        engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
        out = []
        for m in feed(scenario, seed=3):
            if isinstance(m, RadarPlot | GpsFix):
                out += take(engine, m, now=m.t_s)
        out += engine.on_tick(1e9)
        assert Counter(p.status for p in out) == {"uncorrected": 1, "corrected": 399}
        assert engine.rejected == []
        state = engine.bias_state("R1")
        assert "internal_error" not in state.counters
        assert state.range_m == pytest.approx(80.0, abs=0.01)
        assert math.isfinite(state.variance_range_m2 or math.nan)
        assert np.isfinite(state.bearing_rad)
