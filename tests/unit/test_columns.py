"""Columnar scans: one contract with the row models, checked as arrays with the rows' reasons."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pydantic_core
import pytest

from errxfer.schemas import codec, columns
from errxfer.schemas.columns import (
    ARROW_ENCODING,
    CorrectedScanColumns,
    RadarScanColumns,
    decode_arrow,
    decode_json,
    encode_arrow,
    encode_json,
    of_rows,
)
from errxfer.schemas.jsonschema import ARROW_DIR
from errxfer.schemas.messages import CorrectedPlot, CorrectedScan, RadarPlot, RadarScan
from errxfer.services.core.plausibility import Bounds, Implausible, Sample, Source

GOOD = {
    "schema_version": 1,
    "sensor_id": "R1",
    "scan": 7,
    "t_s": 100.0,
    "target_id": "T1",
    "range_m": 30_000.0,
    "bearing_rad": 0.5,
    "sigma_range_m": 50.0,
    "sigma_bearing_rad": 0.001,
    "altitude_m": 3000.0,
}
BAD_VALUES: dict[
    str, list[object]
] = {  # per column: values the row model refuses, for each of its reasons
    "t_s": [-1.0, 2e10, math.nan, math.inf],
    "range_m": [-5.0, 2e8, math.nan, -math.inf],
    "bearing_rad": [-math.pi, 4.0, math.nan],
    "sigma_range_m": [0.0, -1.0, 2e6, math.inf],
    "sigma_bearing_rad": [0.0, 4.0, math.nan],
    "altitude_m": [-2e4, 2e5, math.nan],
    "target_id": ["bad id!", "", "x" * 65],
    "plot_id": [-1],
}


def _rows() -> list[dict]:
    """Good rows with one bad value each between them, and the row model's reason for each."""
    rows = []
    for column, values in BAD_VALUES.items():
        for v in values:
            rows.append({**GOOD, column: v})
            rows.append(dict(GOOD))
    for i, r in enumerate(rows):
        if r.get("plot_id") != -1:
            r["plot_id"] = i
    return rows


def _reason(row: dict) -> str | None:
    """The per-plot path's verdict on a row: the codec's reason, or None if it is valid."""
    payload = pydantic_core.to_json(row, inf_nan_mode="constants")
    try:
        codec.decode(RadarPlot, payload)
    except codec.DecodeError as exc:
        return exc.reason
    return None


def _lists(rows: list[dict]) -> dict[str, list]:
    names = [n for n in RadarPlot.model_fields if n not in ("schema_version", "sensor_id", "scan")]
    return {n: [r.get(n) for r in rows] for n in names if any(r.get(n) is not None for r in rows)}


def _arrow(lists: dict[str, list]) -> bytes:
    """An Arrow IPC stream written by pyarrow alone (NaN a value, None a null)."""
    meta = {"message": "RadarScanColumns", "schema_version": "2", "sensor_id": "R1", "scan": "7"}
    batch = pa.record_batch({n: pa.array(v) for n, v in lists.items()}, metadata=meta)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as writer:
        writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def test_bad_rows_are_refused_alone_with_the_row_models_reasons_in_json_and_arrow():
    rows = _rows()
    want = [_reason(r) for r in rows]
    assert want.count(None) == len(rows) // 2  # every bad value is bad for the row model too
    lists = _lists(rows)
    doc = {"schema_version": 2, "sensor_id": "R1", "scan": 7, **lists}
    as_json = decode_json(RadarScanColumns, pydantic_core.to_json(doc, inf_nan_mode="constants"))
    as_arrow = decode_arrow(RadarScanColumns, _arrow(lists))
    for got in (as_json, as_arrow):
        assert {r.row: r.reason for r in got.refused} == {
            i: w for i, w in enumerate(want) if w is not None
        }
        kept = [m.model_dump() for m in got.messages()]
        assert kept == [
            RadarPlot(**r).model_dump() for r, w in zip(rows, want, strict=True) if w is None
        ]


def test_json_types_are_strict_per_row_and_a_null_is_a_missing_field():
    rows = [dict(GOOD, plot_id=i) for i in range(4)]
    doc = {"schema_version": 2, "sensor_id": "R1", "scan": 7, **_lists(rows)}
    doc["range_m"] = [30_000.0, True, "30000", None]
    doc["plot_id"] = [0, 1.5, 2, 3]
    got = decode_json(RadarScanColumns, pydantic_core.to_json(doc))
    assert [(r.row, r.reason) for r in got.refused] == [
        (1, "wrong_type"),
        (2, "wrong_type"),
        (3, "missing_field"),
    ]
    assert len(got) == 1
    for one in ({"range_m": 30_000.0}, {"range_m": True}):  # the row model agrees
        reason = _reason({**GOOD, "plot_id": 0, **one})
        assert reason == (None if one["range_m"] is not True else "wrong_type")


def test_a_message_that_is_not_a_columnar_scan_is_refused_whole():
    good = {"schema_version": 2, "sensor_id": "R1", "scan": 7, **_lists([dict(GOOD, plot_id=0)])}
    for change, reason in (
        ({"range_m": [1.0, 2.0]}, "column_length"),
        ({"colour": [1]}, "unknown_field"),
        ({"range_m": None}, "missing_field"),
        ({"scan": -1}, "schema"),
        ({"elevation_rad": [0.1]}, "missing_field"),  # without its sigma
    ):
        with pytest.raises(codec.DecodeError) as exc:
            decode_json(RadarScanColumns, pydantic_core.to_json({**good, **change}))
        assert exc.value.reason == reason
    with pytest.raises(codec.DecodeError) as exc:
        decode_arrow(RadarScanColumns, b"not arrow")
    assert exc.value.reason == "invalid_arrow"


def test_arrow_is_accepted_only_on_scan_keys_and_json_versions_are_told_apart():
    plots = [RadarPlot(**{**GOOD, "plot_id": i, "range_m": 1000.0 + i}) for i in range(3)]
    rows = RadarScan(sensor_id="R1", scan=7, plots=plots)
    batch = of_rows(RadarScanColumns, "R1", 7, plots)
    arrow = encode_arrow(batch)
    with pytest.raises(codec.DecodeError) as exc:
        columns.decode_sample(RadarPlot, arrow, ARROW_ENCODING)
    assert exc.value.reason == "wrong_encoding"
    with pytest.raises(codec.DecodeError) as exc:
        columns.decode_sample(RadarScan, arrow, "application/json;RadarPlot")
    assert exc.value.reason == "wrong_encoding"
    for payload, encoding in (
        (arrow, ARROW_ENCODING),
        (encode_json(batch), "application/json;RadarScanColumns"),
        (encode_json(batch), None),
        (encode_json(batch), "application/json"),
    ):
        got = columns.decode_sample(RadarScan, payload, encoding)
        assert isinstance(got, columns.Columns)
        assert got.row_wise() == rows
    assert columns.decode_sample(RadarScan, codec.encode(rows), None) == rows


def test_row_payloads_are_the_row_models_json_byte_for_byte():
    plots = [RadarPlot(**{**GOOD, "plot_id": i, "range_m": 1000.0 + i / 3}) for i in range(4)]
    plots[1] = plots[1].model_copy(update={"target_id": None, "altitude_m": None})
    batch = of_rows(RadarScanColumns, "R1", 7, plots)
    assert batch.row_payloads() == [codec.encode(p) for p in plots]
    assert [batch.row(i) for i in range(len(plots))] == batch.messages() == plots
    assert batch.row_wise_payload() == codec.encode(RadarScan(sensor_id="R1", scan=7, plots=plots))
    c = CorrectedPlot(
        sensor_id="R1",
        scan=7,
        plot_id=3,
        t_s=1.0,
        range_m=1.0,
        bearing_rad=0.1,
        elevation_rad=0.2,
        covariance=((1.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 3.0)),
        systematic_range_m=1.0,
        systematic_bearing_rad=0.0,
        systematic_elevation_rad=0.0,
        random_range_m=0.0,
        random_bearing_rad=0.0,
        random_elevation_rad=0.0,
        rho_bearing=0.5,
        status="bias_only",
        reason="why",
    )
    corrected = of_rows(CorrectedScanColumns, "R1", 7, [c])
    assert corrected.row_payloads() == [codec.encode(c)]
    assert corrected.row(0) == c
    for decode, encode in ((decode_arrow, encode_arrow), (decode_json, encode_json)):
        assert decode(CorrectedScanColumns, encode(corrected)).messages() == [c]


def test_strings_are_written_as_the_serializer_writes_them_past_the_cache_bound():
    """`_json_string` keeps the JSON of the strings it wrote, and forgets them all when it holds
    too many: each string, None and one with quotes, written as `to_json` writes it, before
    and after."""
    strings = [None, 'a "quoted" reason, with a comma', *[f"r{i}" for i in range(5000)]]
    for s in [*strings, *strings[:3]]:
        assert columns._json_string(s) == pydantic_core.to_json(s)
    assert len(columns._json_strings) <= columns._JSON_STRINGS


def test_the_arrow_schemas_are_the_row_models_fields_and_their_files_read_back():
    for model, row in ((RadarScanColumns, RadarPlot), (CorrectedScanColumns, CorrectedPlot)):
        schema = columns.arrow_schema(model)
        fields = [n for n in row.model_fields if n not in ("schema_version", "sensor_id", "scan")]
        assert schema.names == fields
        assert list(model.model_fields) == ["schema_version", "sensor_id", "scan", *fields]
        on_file = pa.ipc.read_schema(
            pa.py_buffer((ARROW_DIR / f"{model.__name__}.arrow").read_bytes())
        )
        assert on_file.equals(schema, check_metadata=True)
        for f in schema:  # a column may be null exactly where the row's field may be None
            info = row.model_fields[f.name]
            assert f.nullable == (not info.is_required() and info.default is None)


@pytest.mark.parametrize("seed", range(20))
def test_a_batch_is_admitted_exactly_when_its_plots_one_by_one_would_be(seed):
    rng = np.random.default_rng(seed)
    bounds = Bounds(max_time_jump_s=5.0, max_scan_jump=2, max_speed_mps=math.inf, confirm=3)
    one, batch = Source(), Source()
    k, t, recv = 0, 0.0, 0.0
    for _ in range(60):
        k += int(rng.choice([1, 1, 1, 2, 5, -3]))
        t += float(rng.choice([1.0, 1.0, 4.0, 9.0, -7.0]))
        recv += float(rng.choice([1.0, 0.0, 20.0]))
        times = np.sort(t + rng.uniform(-0.5, 0.5, int(rng.integers(2, 6))))
        if rng.random() < 0.2:
            times[-1] += rng.choice([-6.0, 6.0])
        admitted = batch.admit_batch(times, recv, k, bounds)
        verdicts: list[int | None] = []
        for s in times:
            try:
                a = one.admit(Sample(float(s), recv, k), bounds)
                one.commit(a)
                verdicts.append(a.index)
            except Implausible:
                verdicts.append(None)
        if admitted is not None:
            assert verdicts == [0] * len(times)  # all in the current epoch, one by one too
            batch.commit(admitted)
            assert batch.epochs[0].t_s == one.epochs[0].t_s
            assert batch.epochs[0].scan == one.epochs[0].scan
            assert batch.epochs[0].periods_s == one.epochs[0].periods_s
        else:
            assert not batch.epochs or verdicts != [0] * len(times)
            batch = _copy(one)  # the engine files such a batch row by row


def _copy(source: Source) -> Source:
    return Source(list(source.epochs), source.candidate)


def test_tail_shows_an_arrow_scan_as_its_columnar_json():
    from errxfer.services.bus.inbox import Received
    from errxfer.services.recording.tail import line

    plots = [RadarPlot(**{**GOOD, "plot_id": i, "range_m": 1000.0 + i}) for i in range(3)]
    batch = of_rows(RadarScanColumns, "R1", 7, plots)
    shown = json.loads(
        line(Received("errxfer/radar_scan/R1", encode_arrow(batch), ARROW_ENCODING, 1.0))
    )
    assert shown["payload"] == json.loads(encode_json(batch))
    assert shown["payload"]["range_m"] == [1000.0, 1001.0, 1002.0]


def test_row_json_is_the_models_byte_for_byte_for_awkward_values():
    plots = []
    for i, (r, t, why) in enumerate(
        (
            (1e-05, 1e9 + 1e-6, 'a "quoted", 100% odd reason: é, \\ ,'),
            (0.0, 1.5e-300, "x"),
            (12345678.123, 0.1 + 0.2, "[[1,2]],{}"),
        )
    ):
        plots.append(
            CorrectedPlot(
                sensor_id="R-1.x",
                scan=7,
                plot_id=i,
                t_s=t,
                target_id=None if i == 1 else f"T{i}",
                range_m=r,
                bearing_rad=-0.0,
                elevation_rad=0.2,
                covariance=((1e-12, -0.0, 3.0), (0.5, 2e20, 0.0), (0.0, 0.0, 3.0)),
                systematic_range_m=-1e-7,
                systematic_bearing_rad=0.0,
                systematic_elevation_rad=None if i == 2 else 1.0,
                random_range_m=0.0,
                random_bearing_rad=0.0,
                random_elevation_rad=0.0,
                rho_bearing=0.5 if i else None,
                status="bias_only",
                reason=why,
            )
        )
    plots += [p.model_copy(update={"plot_id": p.plot_id + 3 * k}) for k in (1, 2) for p in plots]
    for few in (plots[:1], plots[:3], plots):
        batch = of_rows(CorrectedScanColumns, "R-1.x", 7, few)
        assert batch.row_payloads() == [codec.encode(p) for p in few]
        assert batch.row_wise_payload() == codec.encode(
            CorrectedScan(sensor_id="R-1.x", scan=7, plots=few)
        )
    assert of_rows(CorrectedScanColumns, "R1", 7, []).row_payloads() == []


def test_arrow_columns_of_another_number_type_or_nullable_are_read_as_their_own():
    rows = [dict(GOOD, plot_id=i, range_m=1000.0 + i) for i in range(3)]
    lists = _lists(rows)
    meta = {"message": "RadarScanColumns", "schema_version": "2", "sensor_id": "R1", "scan": "7"}
    arrays = {n: pa.array(v) for n, v in lists.items()}
    arrays["plot_id"] = pa.array(lists["plot_id"], type=pa.int32())
    arrays["t_s"] = pa.array([100, 100, 100], type=pa.int64())
    batch = pa.record_batch(arrays, metadata=meta)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as writer:
        writer.write_batch(batch)
    got = decode_arrow(RadarScanColumns, sink.getvalue().to_pybytes())
    assert got.messages() == [RadarPlot(**r) for r in rows]
    assert decode_arrow(RadarScanColumns, encode_arrow(got)).messages() == got.messages()
    with pytest.raises(codec.DecodeError) as exc:  # a schema and no batch
        decode_arrow(RadarScanColumns, columns.arrow_schema(RadarScanColumns).serialize())
    assert exc.value.reason == "invalid_arrow"


def test_a_scan_written_from_the_published_schemas_alone_is_read_as_its_rows():
    """What a client builds from schemas/json and schemas/arrow: the JSON without the optional
    `schema_version` (its default is 2) under its declared encoding; the Arrow batch of the
    .arrow file's every column, a 2-D radar's elevation all null, or with no metadata but
    `sensor_id` and `scan`. Each is the same 2-D scan as its rows."""
    rows = [dict(GOOD, plot_id=i, range_m=1000.0 + i) for i in range(3)]
    want = [RadarPlot(**r) for r in rows]
    doc = {"sensor_id": "R1", "scan": 7, **_lists(rows)}
    for encoding in ("application/json;RadarScanColumns", ARROW_ENCODING):
        if encoding == ARROW_ENCODING:
            schema = pa.ipc.read_schema(pa.memory_map(str(ARROW_DIR / "RadarScanColumns.arrow")))
            arrays = [pa.array(doc.get(f.name, [None] * 3), type=f.type) for f in schema]
            meta = {**schema.metadata, b"sensor_id": b"R1", b"scan": b"7"}
            batch = pa.record_batch(arrays, schema=schema.with_metadata(meta))
            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, batch.schema) as writer:
                writer.write_batch(batch)
            payloads = [sink.getvalue().to_pybytes(), _arrow(_lists(rows))]
            bare = pa.record_batch(
                {n: pa.array(v) for n, v in _lists(rows).items()},
                metadata={"sensor_id": "R1", "scan": "7"},
            )
            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, bare.schema) as writer:
                writer.write_batch(bare)
            payloads.append(sink.getvalue().to_pybytes())
        else:
            payloads = [json.dumps(doc).encode()]
            nulls = {"elevation_rad": [None] * 3, "sigma_elevation_rad": [None] * 3}
            payloads.append(json.dumps({**doc, **nulls}).encode())
        for payload in payloads:
            got = columns.decode_sample(RadarScan, payload, encoding)
            assert isinstance(got, columns.Columns)
            assert "elevation_rad" not in got.data  # a 2-D scan
            assert got.messages() == want
    with pytest.raises(codec.DecodeError) as exc:  # a version from the future is not taken
        columns.decode_sample(
            RadarScan, json.dumps({**doc, "schema_version": 3}).encode(), "application/json"
        )
    assert exc.value.reason == "unknown_schema_version"


def test_an_arrow_scan_split_into_several_batches_is_read_whole():
    """A writer may split a table into several record batches (`write_table` of a chunked
    table): every plot is read, none dropped after the first batch."""
    rows = [dict(GOOD, plot_id=i, range_m=1000.0 + i) for i in range(5)]
    meta = {"sensor_id": "R1", "scan": "7"}
    table = pa.table({n: pa.array(v) for n, v in _lists(rows).items()}).replace_schema_metadata(
        meta
    )
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        for batch in table.to_batches(max_chunksize=2):
            writer.write_batch(batch)
    got = decode_arrow(RadarScanColumns, sink.getvalue().to_pybytes())
    assert got.messages() == [RadarPlot(**r) for r in rows]
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema):
        pass  # a schema, no batch
    with pytest.raises(codec.DecodeError) as exc:
        decode_arrow(RadarScanColumns, sink.getvalue().to_pybytes())
    assert exc.value.reason == "invalid_arrow"


def test_a_row_wise_scan_with_bad_plots_keeps_its_good_ones():
    """A RadarScan whose fault is some of its plots: each refused alone with the reason it would
    have on radar/ (another scan's plot: `schema`; a repeated plot id: `duplicate`), the others
    kept, marked as rows (schema_version 1); a fault of the scan itself still refuses it whole."""
    rows = [dict(GOOD, plot_id=i, range_m=1000.0 + i) for i in range(6)]
    rows[1]["range_m"] = -5.0
    rows[2]["plot_id"] = 2.0
    rows[3]["scan"] = 8
    rows[5]["plot_id"] = 4
    doc = {"sensor_id": "R1", "scan": 7, "plots": rows}
    for encoding in ("application/json;RadarScan", None):
        got = columns.decode_sample(RadarScan, json.dumps(doc).encode(), encoding)
        assert isinstance(got, columns.Columns)
        assert got.schema_version == 1
        assert got.messages() == [RadarPlot(**rows[0]), RadarPlot(**rows[4])]
        assert [(r.plot_id, r.reason) for r in got.refused] == [
            (1, "out_of_range"),
            (None, "wrong_type"),
            (3, "schema"),
            (4, "duplicate"),
        ]
    for whole, reason in (
        ({**doc, "scan": -1}, "out_of_range"),
        ({**doc, "colour": 1}, "unknown_field"),
        ({**doc, "plots": 5}, "wrong_type"),
    ):
        with pytest.raises(codec.DecodeError) as exc:
            columns.decode_sample(RadarScan, json.dumps(whole).encode(), None)
        assert exc.value.reason == reason


def test_a_plot_without_elevation_in_a_3d_scan_is_refused_alone():
    """A 3-D radar's scan (it has elevations) with a row that has none: that row refused as a
    2-D plot of a 3-D radar is (`dimension_mismatch`), in JSON and Arrow; its neighbours kept."""
    rows = [
        dict(GOOD, plot_id=i, range_m=1000.0 + i, elevation_rad=0.03, sigma_elevation_rad=5e-4)
        for i in range(3)
    ]
    rows[1].update(elevation_rad=None, sigma_elevation_rad=None)
    lists = _lists(rows)
    doc = {"schema_version": 2, "sensor_id": "R1", "scan": 7, **lists}
    for got in (
        decode_json(RadarScanColumns, json.dumps(doc).encode()),
        decode_arrow(RadarScanColumns, _arrow(lists)),
    ):
        assert got.messages() == [RadarPlot(**rows[0]), RadarPlot(**rows[2])]
        assert [(r.plot_id, r.reason) for r in got.refused] == [(1, "dimension_mismatch")]
