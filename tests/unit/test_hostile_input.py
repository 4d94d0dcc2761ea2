"""Hostile payloads on the radar keys, each found by probing the decoders and the correction's
handler with what a faulty feed or an attacker may send: every one is refused with a specific
reason (or, where it is a good scan in a form the contract did not foresee, taken whole), never
a crash of the process, never an `internal_error`, and the good plots around it are corrected
exactly as without it.

A crash is looked for in a child process, so that a regression fails its test rather than
ending the run.
"""

from __future__ import annotations

import ast
import json
import random
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from errxfer.schemas import codec
from errxfer.schemas.codec import DecodeError
from errxfer.schemas.columns import (
    ARROW_ENCODING,
    Columns,
    RadarScanColumns,
    decode_arrow,
    decode_json,
    decode_sample,
    encode_arrow,
    encode_json,
    of_rows,
)
from errxfer.schemas.messages import CorrectedPlot, CorrectedScan, RadarPlot, RadarScan
from errxfer.services.bus.inbox import Received
from tests.unit.test_fuzz import CLEAN, GOOD_ITEMS, NOW, service

ROOT = Path(__file__).resolve().parents[2]
PLOT = RadarPlot(
    sensor_id="R1",
    scan=5,
    plot_id=0,
    t_s=1000.0,
    range_m=1e4,
    bearing_rad=0.3,
    sigma_range_m=50.0,
    sigma_bearing_rad=1e-3,
    target_id="T2",
    altitude_m=100.0,
)


def scan(n: int = 5, first_id: int = 0):
    plots = [
        PLOT.model_copy(update={"plot_id": first_id + i, "target_id": None if i % 2 else "T2"})
        for i in range(n)
    ]
    return of_rows(RadarScanColumns, "R1", 5, plots)


def stream(table: pa.Table | pa.RecordBatch) -> bytes:
    """An IPC stream as a client's writer makes it (one batch per chunk of a table)."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        if isinstance(table, pa.Table):
            writer.write_table(table)
        else:
            writer.write_batch(table)
    return sink.getvalue().to_pybytes()


def table() -> pa.Table:
    return pa.ipc.open_stream(encode_arrow(scan())).read_all()


def retyped(name: str, values: pa.Array) -> bytes:
    t = table()
    return stream(t.set_column(t.schema.get_field_index(name), name, values))


def in_child(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    """Run code in a fresh interpreter (a crash there is its exit status, not ours)."""
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


# -- Arrow: a forged or corrupt stream never crashes the process ----------------------------------
def forged_type() -> bytes:
    """A good scan whose first message claims a type no IPC message has (its header's union
    type byte changed; found by asking pyarrow which byte makes it `unknown`). pyarrow 27 read
    it as a schema without looking, and the process died (SIGSEGV)."""
    good = encode_arrow(scan())
    for i in range(8, 64):
        for value in (0, 89, 224):
            bad = good[:i] + bytes([value]) + good[i + 1 :]
            try:
                if pa.ipc.read_message(pa.BufferReader(bad)).type == "unknown":
                    return bad
            except (pa.ArrowException, OSError):
                continue
    raise AssertionError("no header type byte found")


def mutated(seed: int, count: int) -> list[bytes]:
    """Seeded corruptions of a good scan: a few bytes, or an int32 or int64 (a length, an
    offset, a count) set to a value that lies."""
    good = encode_arrow(scan())
    rnd = random.Random(seed)
    out = []
    for _ in range(count):
        b = bytearray(good)
        for _ in range(rnd.randint(1, 4)):
            i, u = rnd.randrange(len(b) - 8), rnd.random()
            if u < 0.5:
                b[i] = rnd.randrange(256)
            elif u < 0.8:
                b[i : i + 8] = struct.pack("<q", rnd.choice([0, -1, 5, 1000, 2**31, 2**62]))
            else:
                b[i : i + 4] = struct.pack("<i", rnd.choice([0, -1, 1, 8, 64, 2**31 - 1]))
        out.append(bytes(b))
    return out


def decoded_or_refused(payloads: list[bytes]) -> list[str]:
    """Each payload decoded ("ok") or refused (its reason); anything else raises."""
    reasons = []
    for payload in payloads:
        try:
            columns = decode_arrow(RadarScanColumns, payload)
            for v in columns.data.values():
                v.tolist()
            reasons.append("ok")
        except DecodeError as exc:
            reasons.append(exc.reason)
    return reasons


def test_a_forged_message_type_is_refused_not_a_crash():
    done = in_child(
        """
        from tests.unit.test_hostile_input import decoded_or_refused, forged_type
        print(decoded_or_refused([forged_type()]))
        """
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "['invalid_arrow']"


def test_corrupt_arrow_streams_are_refused_never_a_crash():
    """6,000 seeded corruptions (before: the process died within the first few thousand, on a
    forged message type or on string offsets read out of bounds)."""
    done = in_child(
        """
        from collections import Counter
        from tests.unit.test_hostile_input import decoded_or_refused, mutated
        print(dict(Counter(decoded_or_refused(mutated(1, 3000) + mutated(2, 3000)))))
        """
    )
    assert done.returncode == 0, done.stderr[-2000:]
    reasons = ast.literal_eval(done.stdout)
    assert set(reasons) <= {
        "ok",
        "invalid_arrow",
        "unknown_field",
        "unknown_schema_version",
        "wrong_schema",
        "schema",
        "missing_field",
        "wrong_type",
    }
    assert reasons["invalid_arrow"] > 1000


def lying_offsets() -> bytes:
    """A good scan whose string column's last offset points far outside its data."""
    good = encode_arrow(scan())
    offsets = table().column("target_id").chunk(0).buffers()[1].to_pybytes()
    assert good.count(offsets) == 1
    at = good.index(offsets) + 4 * 5  # the last of the 5 rows' 6 offsets
    return good[:at] + struct.pack("<i", 2**31 - 1) + good[at + 4 :]


def test_lying_offsets_are_refused_not_a_crash():
    """Before: its strings were read out of bounds (SIGSEGV)."""
    done = in_child(
        """
        from tests.unit.test_hostile_input import decoded_or_refused, lying_offsets
        print(decoded_or_refused([lying_offsets()]))
        """
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "['invalid_arrow']"


# -- Arrow: a column no int64 holds, text that is not UTF-8 --------------------------------------
@pytest.mark.parametrize(
    "values",
    [
        pa.array([0.0, 1.5, 2.0, 3.0, 4.0]),
        pa.array([0.0, float("nan"), 2.0, 3.0, 4.0]),
        pa.array([0, 2**63, 2, 3, 4], pa.uint64()),
    ],
    ids=["fraction", "nan", "uint64"],
)
def test_a_plot_id_column_no_int64_holds_is_wrong_type(values):
    with pytest.raises(DecodeError) as refused:
        decode_arrow(RadarScanColumns, retyped("plot_id", values))
    assert refused.value.reason == "wrong_type"


def test_an_integer_plot_id_column_of_another_width_is_taken():
    columns = decode_arrow(RadarScanColumns, retyped("plot_id", pa.array(range(5), pa.uint32())))
    assert columns.data["plot_id"].tolist() == [0, 1, 2, 3, 4]
    assert columns.data["plot_id"].dtype == np.int64


def test_text_that_is_not_utf8_is_refused_with_its_reason():
    good = encode_arrow(scan())
    cases = {
        b"range_m": (b"\xffange_m", "invalid_arrow"),  # a column's name
        b"R1": (b"\xff\xfe", "schema"),  # the sensor_id in the metadata
        b"RadarScanColumns": (b"\xffadarScanColumns", "wrong_schema"),  # the message's name
    }
    for text, (bad_text, reason) in cases.items():
        assert good.count(text) >= 1
        with pytest.raises(DecodeError) as refused:
            decode_arrow(RadarScanColumns, good.replace(text, bad_text))
        assert refused.value.reason == reason, text


# -- Arrow: a stream of several batches is read whole ----------------------------------
def test_a_stream_of_several_batches_is_read_whole():
    """A client's writer makes a batch per chunk of its table: before, every row after the first
    batch was dropped, silently."""
    two = pa.concat_tables(
        [table(), pa.ipc.open_stream(encode_arrow(scan(3, first_id=10))).read_all()]
    )
    columns = decode_arrow(RadarScanColumns, stream(two))
    assert columns.data["plot_id"].tolist() == [0, 1, 2, 3, 4, 10, 11, 12]
    assert columns.refused == ()
    assert (columns.sensor_id, columns.scan) == ("R1", 5)


# -- integers beyond 64 bits --------------------------------------------------------------------
@pytest.mark.parametrize("big", [2**63, 2**64, 10**30])
def test_integers_beyond_64_bits_are_out_of_range(big):
    """The wire's integers are int64 (an Arrow column's): beyond, a plot is `out_of_range`, a
    columnar scan's row alone (before: an OverflowError, `internal_error` for the whole scan)."""
    for field in ("plot_id", "scan"):
        doc = json.loads(codec.encode(PLOT)) | {field: big}
        with pytest.raises(DecodeError) as refused:
            codec.decode(RadarPlot, json.dumps(doc).encode())
        assert refused.value.reason == "out_of_range"
    rows = json.loads(codec.encode(RadarScan(sensor_id="R1", scan=5, plots=[PLOT])))
    rows["plots"][0]["plot_id"] = big
    taken = decode_sample(RadarScan, json.dumps(rows).encode(), None)  # the plot alone refused
    assert isinstance(taken, Columns) and len(taken) == 0
    assert [(r.row, r.reason) for r in taken.refused] == [(0, "out_of_range")]
    doc = json.loads(encode_json(scan()))
    doc["plot_id"][2] = big
    columns = decode_json(RadarScanColumns, json.dumps(doc).encode())
    assert columns.data["plot_id"].tolist() == [0, 1, 3, 4]
    assert [(r.row, r.reason) for r in columns.refused] == [(2, "out_of_range")]
    doc = json.loads(encode_json(scan())) | {"scan": big}
    with pytest.raises(DecodeError) as refused:
        decode_json(RadarScanColumns, json.dumps(doc).encode())
    assert refused.value.reason == "schema"


# -- through the correction's handler ----------------------------------------------------------
AT = next(i for i, (key, _) in enumerate(GOOD_ITEMS) if i >= 40 and "/radar/" in key)


def handled(bad: list[tuple[str, bytes, str]], after: int = AT):
    """The good stream with the bad samples (key, payload, encoding) after its `after`-th."""
    svc, node = service()
    items = [(k, p, codec.DEFAULT_ENCODING) for k, p in GOOD_ITEMS]
    items[after + 1 : after + 1] = bad
    for i, (key, payload, encoding) in enumerate(items):
        now = NOW + i * 1e-4
        svc.take(Received(key, payload, encoding, now), now)
        svc.tick(now)
    svc.tick(NOW + 1e6)
    corrected = [m for _, m in node.published if isinstance(m, CorrectedPlot)]
    return corrected, node


def test_a_plot_id_beyond_64_bits_is_rejected_and_its_neighbours_go_out_whole():
    """Before: the plot was taken, and its scan's plot ids came out as floats ("plot_id":1.0),
    which no subscriber decodes (the stand-in node decodes every payload it is given)."""
    key, payload = GOOD_ITEMS[AT]
    doc = json.loads(payload) | {"plot_id": 2**63, "target_id": None}
    corrected, node = handled([(key, json.dumps(doc).encode(), codec.DEFAULT_ENCODING)])
    assert [c.model_dump() for c in corrected] == [c.model_dump() for c in CLEAN]
    assert [r.reason for r in node.rejections] == ["out_of_range"]


def test_hostile_arrow_scans_are_rejected_and_the_good_stream_goes_on():
    key = GOOD_ITEMS[AT][0].replace("/radar/", "/radar_scan/")
    bad = [
        (key, payload, ARROW_ENCODING)
        for payload in (
            retyped("plot_id", pa.array([0.0, 1.5, 2.0, 3.0, 4.0])),
            encode_arrow(scan()).replace(b"R1", b"\xff\xfe"),
            encode_arrow(scan()).replace(b"range_m", b"\xffange_m"),
        )
    ]
    corrected, node = handled(bad)
    assert [c.model_dump() for c in corrected] == [c.model_dump() for c in CLEAN]
    assert [r.reason for r in node.rejections] == ["wrong_type", "schema", "invalid_arrow"]


def test_a_scan_of_which_nothing_is_taken_leaves_the_sensors_outputs_as_they_were():
    """A radar_scan whose every plot is refused (its clock, its scan number) once switched the
    sensor's answers to corrected scans for good: its per-plot feed's plots went out on
    corrected_scan/ in Arrow, and a subscriber of corrected/ got none of them any more."""
    key = GOOD_ITEMS[AT][0].replace("/radar/", "/radar_scan/")
    plot = RadarPlot.model_validate_json(GOOD_ITEMS[AT][1])
    ahead = [plot.model_copy(update={"scan": plot.scan + 1000, "plot_id": i}) for i in range(3)]
    bad = [
        (key, encode_arrow(scan()), ARROW_ENCODING),  # t_s 1000: clock_skew, every plot
        (
            key,
            encode_arrow(of_rows(RadarScanColumns, "R1", plot.scan + 1000, ahead)),
            ARROW_ENCODING,
        ),
    ]
    corrected, node = handled(bad)
    assert [c.model_dump() for c in corrected] == [c.model_dump() for c in CLEAN]
    assert not [key for key, _ in node.published if "/corrected_scan/" in key]
    assert {r.reason for r in node.rejections} == {"clock_skew", "scan_jump"}


@pytest.mark.parametrize("form", ["rows", "arrow"])
def test_a_large_scan_is_answered_in_parts_each_one_decodes(form):
    """A scan's plots in two messages taken together (6,000 plots each; rows: 5,000), each
    within the limits: before, the answer was one message of 12,000 rows (arrow) or 6.4 MB
    (rows), which every subscriber refuses as too_large; now it is the scan's parts, each within
    `MAX_ROWS` and `MAX_BATCH_BYTES`, every plot in one of them once."""
    key, payload = GOOD_ITEMS[AT]
    plot = RadarPlot.model_validate_json(payload)
    after = next(  # the scan's last plot: the big parts come before the next scan's first
        i
        for i in range(AT, len(GOOD_ITEMS))
        if f'"scan":{plot.scan + 1},' in GOOD_ITEMS[i][1].decode()
    )
    n = 5_000 if form == "rows" else 6_000
    parts = []
    for k in range(2):
        many = [
            plot.model_copy(update={"plot_id": 1000 + k * n + i, "target_id": None})
            for i in range(n)
        ]
        if form == "rows":
            sample = codec.encode(RadarScan(sensor_id="R1", scan=plot.scan, plots=many))
            parts.append((sample, codec.encoding(RadarScan)))
        else:
            sample = encode_arrow(of_rows(RadarScanColumns, "R1", plot.scan, many))
            parts.append((sample, ARROW_ENCODING))
    svc, node = service()
    answers: list[tuple[int, list[int]]] = []  # each answer's bytes and plot ids

    def keep(key: str, payload: bytes, encoding: str) -> None:
        if "/corrected_scan/" in key:
            m = decode_sample(CorrectedScan, payload, encoding)  # raises if too large
            if isinstance(m, CorrectedScan):
                answers.append((len(payload), [p.plot_id for p in m.plots]))
            else:
                assert isinstance(m, Columns)
                answers.append((len(payload), m.data["plot_id"].tolist()))

    node.publish_raw = keep  # type: ignore[method-assign]
    scan_key = key.replace("/radar/", "/radar_scan/")
    for i, (good_key, good) in enumerate(GOOD_ITEMS):
        now = NOW + i * 1e-4
        if i == after:
            for sample, encoding in parts:  # taken together, then the tick
                svc.take(Received(scan_key, sample, encoding, now), now)
        svc.take(Received(good_key, good, codec.DEFAULT_ENCODING, now), now)
        svc.tick(now)
    svc.tick(NOW + 1e6)
    assert node.rejections == []
    ids = [i for _, got in answers for i in got if i >= 1000]
    assert sorted(ids) == list(range(1000, 1000 + 2 * n))
    assert len(answers) > 2 and max(size for size, _ in answers) <= codec.MAX_BATCH_BYTES


# -- Arrow: a small payload that would decode into gigabytes -------------------------------------
AMPLIFIED = """
import sys
from pathlib import Path
import pyarrow as pa
from errxfer.schemas.codec import DecodeError
from errxfer.schemas.columns import ARROW_ENCODING, decode_sample
from errxfer.schemas.messages import RadarScan

for path in sorted(Path(sys.argv[1]).iterdir()):
    try:
        decode_sample(RadarScan, path.read_bytes(), ARROW_ENCODING)
        reason = "ok"
    except DecodeError as exc:
        reason = exc.reason
    print(path.name, reason, pa.default_memory_pool().max_memory())
"""


def amplified() -> dict[str, bytes]:
    """Scans of a few KB that name gigabytes: a body compressed (zstd, lz4: each buffer
    declares its decoded length) of 10 million rows; a `target_id` of 10,000 rows whose every
    row is a dictionary's one value, or a string view of one region, of 100 KB."""
    n, meta = 10_000_000, {"message": "RadarScanColumns", "sensor_id": "R1", "scan": "5"}
    names = ["plot_id", "t_s", "range_m", "bearing_rad", "sigma_range_m", "sigma_bearing_rad"]
    values = [np.zeros(n, np.int64)] + [np.ones(n) for _ in names[1:]]
    big = pa.RecordBatch.from_arrays([pa.array(v) for v in values], names=names)
    out = {}
    for compression in ("zstd", "lz4"):
        sink = pa.BufferOutputStream()
        options = pa.ipc.IpcWriteOptions(compression=compression)
        with pa.ipc.new_stream(sink, big.schema.with_metadata(meta), options=options) as w:
            w.write_batch(big)
        out[compression] = sink.getvalue().to_pybytes()
    rows, length = 10_000, 100_000
    shared = pa.DictionaryArray.from_arrays(pa.array(np.zeros(rows, np.int8)), ["T" * length])
    views = np.zeros(
        (rows, 4), np.int32
    )  # each row's view: its length, its prefix, buffer 0, offset 0
    views[:, 0], views[:, 1] = length, int.from_bytes(b"TTTT", "little")
    data = pa.py_buffer(b"T" * length)
    view = pa.Array.from_buffers(pa.string_view(), rows, [None, pa.py_buffer(views), data])
    t = table()
    t = pa.Table.from_batches([t.to_batches()[0]] * (rows // len(t))).combine_chunks()
    for name, col in (("dictionary", shared), ("string_view", view)):
        at = t.schema.get_field_index("target_id")
        out[name] = stream(
            t.set_column(at, "target_id", col).replace_schema_metadata(t.schema.metadata)
        )
    return out


def test_a_scan_that_would_decode_into_gigabytes_is_refused_before(tmp_path: Path):
    """Each refused (`invalid_arrow`: a compressed body; `too_large`: text whose cast form
    would hold more than a payload may), the Arrow pool's peak in the decoding process a few
    MB. Before, the 10 million rows were decoded before they were counted (460 MB, 1.3 s of
    CPU from 40 KB of zstd), and the 10,000 rows of 100 KB each made 1 GB of text (a payload
    of 4 MB would make 40 GB)."""
    for name, payload in amplified().items():
        assert len(payload) <= codec.MAX_BATCH_BYTES, name
        (tmp_path / name).write_bytes(payload)
    child = in_child(AMPLIFIED, str(tmp_path))
    assert child.returncode == 0, child.stderr
    found = {
        name: (reason, int(peak))
        for name, reason, peak in map(str.split, child.stdout.splitlines())
    }
    assert {name: reason for name, (reason, _) in found.items()} == {
        "zstd": "invalid_arrow",
        "lz4": "invalid_arrow",
        "dictionary": "too_large",
        "string_view": "too_large",
    }
    assert max(peak for _, peak in found.values()) < 64 * 2**20


def test_amplified_scans_are_rejected_and_the_good_stream_goes_on():
    key = GOOD_ITEMS[AT][0].replace("/radar/", "/radar_scan/")
    payloads = amplified()
    corrected, node = handled(
        [(key, payloads[name], ARROW_ENCODING) for name in ("lz4", "dictionary")]
    )
    assert [c.model_dump() for c in corrected] == [c.model_dump() for c in CLEAN]
    assert [r.reason for r in node.rejections] == ["invalid_arrow", "too_large"]
