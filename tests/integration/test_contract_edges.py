"""A client of the published contract at its edges, over real zenoh: plain zenoh and JSON on
the client's side (the service runs in a thread), the replies held to the checked-in JSON Schemas.

A radar's measurement may lie anywhere within its bounds (RadarPlot's `minimum`/`maximum`), and
its bias is whatever the radar has: the correction of a valid plot must be a valid CorrectedPlot
too, whatever the estimate subtracts from it."""

from __future__ import annotations

import json
import math
import re
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pyarrow as pa
import pytest
import zenoh

from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from tests.integration.conftest import TIMEOUT_S, running
from tests.integration.test_security import deployed, secured  # noqa: F401 (fixtures)

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"
ARROW = "application/vnd.apache.arrow.stream"
ROOT = "errxfer"
BIAS = (150.0, 0.002, -0.002)  # the radar's range (m), bearing and elevation (rad) offsets
TARGET = (30_000.0, 10_000.0, 5_000.0)  # the reference, still, m
PERIOD_S = 4.0
SCANS = 5


def _validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(
        json.loads((SCHEMAS / "json" / f"{name}.json").read_text())
    )


class Client:
    """A plain zenoh client: puts JSON, records what comes back on corrected/ and rejected/."""

    def __init__(self, endpoint: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.got: dict[str, list[Any]] = {"corrected": [], "corrected_scan": [], "rejected": []}
        self.changed = threading.Condition()
        self.subscribers = [  # kept: a subscriber dropped is undeclared
            self.session.declare_subscriber(f"{ROOT}/{kind}/**", self._on) for kind in self.got
        ]

    def _on(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        kind = key.split("/")[1]
        if str(sample.encoding) == ARROW:
            doc: Any = (key, pa.ipc.open_stream(payload).read_all())
        else:
            doc = json.loads(payload)
        with self.changed:
            self.got[kind].append(doc)
            self.changed.notify_all()

    def refused(self, key: str) -> list[dict[str, Any]]:
        return [r for r in self.got["rejected"] if r["key"] == f"{ROOT}/{key}"]

    def put(self, key: str, doc: dict[str, Any], schema: str) -> None:
        self.session.put(f"{ROOT}/{key}", json.dumps(doc), encoding=f"application/json;{schema}")

    def wait(self, done: Any, timeout_s: float = TIMEOUT_S) -> bool:
        with self.changed:
            return self.changed.wait_for(done, timeout_s)


def _plot(scan: int, plot_id: int, t: float, z: tuple[float, float, float], **more: Any):
    return {
        "sensor_id": "R1",
        "scan": scan,
        "plot_id": plot_id,
        "t_s": t,
        "range_m": z[0],
        "bearing_rad": z[1],
        "elevation_rad": z[2],
        "sigma_range_m": 20.0,
        "sigma_bearing_rad": 0.0005,
        "sigma_elevation_rad": 0.001,
        **more,
    }


def _reference(c: Client, scan: int, t: float) -> None:
    """The reference's GPS fix at t, then its plot (plot_id 0), offset by BIAS."""
    x, y, h = TARGET
    ground = math.hypot(x, y)
    true = (math.hypot(ground, h), math.atan2(y, x), math.atan2(h, ground))
    seen = (true[0] + BIAS[0], true[1] + BIAS[1], true[2] + BIAS[2])
    c.put(
        "gps/T1",
        {"target_id": "T1", "t_s": t, "x_m": x, "y_m": y, "z_m": h, "sigma_m": 3.0},
        "GpsFix",
    )
    c.put("radar/R1", _plot(scan, 0, t, seen, target_id="T1"), "RadarPlot")


@pytest.fixture
def served(client):
    """A correction of a 3-D radar R1 at the origin (reference T1) and a client, each
    subscribed (a bad plot is answered)."""
    settings = CorrectionSettings(references=["T1"], sites={"R1": (0.0, 0.0, 0.0)})
    with running(CorrectionService(settings, client)):
        c = Client(client.connect[0])
        try:
            probe = {"sensor_id": "probe"}
            deadline = time.monotonic() + TIMEOUT_S
            while not c.got["rejected"]:
                assert time.monotonic() < deadline, "no Rejection of a bad plot"
                c.put("radar/probe", probe, "RadarPlot")
                c.wait(lambda: bool(c.got["rejected"]), 0.5)
            yield c
        finally:
            c.session.close()


@pytest.fixture
def calibrated(served):
    """The correction calibrated by SCANS scans of the reference T1 (its GPS at each scan's
    time, its plot offset by BIAS, without noise); yields the client and the next scan's
    number and time."""
    t0 = time.time() - PERIOD_S * SCANS  # t_s near the wall clock (Unix time, s)
    for k in range(SCANS):
        _reference(served, k, t0 + PERIOD_S * k)
    return served, SCANS, t0 + PERIOD_S * SCANS


def test_a_valid_plot_is_corrected_within_the_bounds_of_corrected_plot(calibrated):
    """Plots that the radar's bias takes past a field's bound once subtracted: one nearer than
    the range bias (corrected range below 0), one nearer the zenith than the elevation bias
    (above π/2), one nearer the nadir; beside an ordinary plot of the same scan. Each comes back
    `corrected`, at the bound it crossed, a valid CorrectedPlot with its systematic part the
    radar's bias, and the ordinary plot with it. Before, the one past π/2 failed the wire's
    check and took its whole scan with it (`internal_error`)."""
    c, k, t = calibrated
    r, b = 20_000.0, 0.5
    _reference(c, k, t)
    plots = {
        1: (50.0, b, 0.1),  # 50 m, the bias 150 m: -100 m
        2: (r, b, math.pi / 2 - 0.001),  # the elevation bias -2 mrad: π/2 + 1 mrad
        3: (r, b, -math.pi / 2),  # rises by 2 mrad: a valid, ordinary correction
        4: (r, b, 0.1),  # an ordinary plot
    }
    for plot_id, z in plots.items():
        c.put("radar/R1", _plot(k, plot_id, t, z), "RadarPlot")
    c.put("radar/R1", _plot(k + 1, 0, t + PERIOD_S, (r, b, 0.1)), "RadarPlot")  # closes scan k
    ids = set(plots)

    def back() -> dict[int, dict[str, Any]]:
        return {p["plot_id"]: p for p in c.got["corrected"] if p["scan"] == k}

    assert c.wait(lambda: ids <= back().keys() or bool(c.refused("radar/R1")))
    assert c.refused("radar/R1") == []
    out = back()
    schema = _validator("CorrectedPlot")
    for plot_id, p in out.items():
        assert list(schema.iter_errors(p)) == [], plot_id
        assert p["status"] == "corrected", (plot_id, p["reason"])
        systematic = (p["systematic_range_m"], p["systematic_bearing_rad"])
        assert systematic == pytest.approx(BIAS[:2], abs=1e-6)
        assert p["systematic_elevation_rad"] == pytest.approx(BIAS[2], abs=1e-6)
    assert out[1]["range_m"] == 0.0  # the bound it crossed
    assert out[2]["elevation_rad"] == math.pi / 2
    assert out[3]["elevation_rad"] == pytest.approx(-math.pi / 2 - BIAS[2], abs=1e-9)
    for plot_id in (2, 3, 4):  # otherwise raw = corrected + systematic + random
        raw = plots[plot_id][0]
        p = out[plot_id]
        assert p["range_m"] + p["systematic_range_m"] + p["random_range_m"] == pytest.approx(raw)
    assert out[4]["elevation_rad"] == pytest.approx(0.1 - BIAS[2], abs=1e-9)


TEXT = {  # the forms of text Arrow's writers use: string, pandas' and polars' large_string,
    # polars' string_view, a pandas category (dictionary); binary is not text
    "string": pa.string(),
    "large_string": pa.large_string(),
    "string_view": pa.string_view(),
    "dictionary": pa.dictionary(pa.int32(), pa.string()),
    "dictionary of large_string": pa.dictionary(pa.int8(), pa.large_string()),
}


def _arrow_scan(
    sensor: str, t: float, target_type: pa.DataType, plot_ids: tuple[Any, Any] = (0, 1)
) -> bytes:
    """A scan of two plots, every column of schemas/arrow/RadarScanColumns.arrow in its own
    type but target_id in `target_type` (and plot_id a float column if `plot_ids` are)."""
    contract = pa.ipc.read_schema(pa.memory_map(str(SCHEMAS / "arrow" / "RadarScanColumns.arrow")))
    plots = [
        _plot(0, plot_ids[i], t, (20_000.0 + i, 0.5, 0.1), target_id=f"X{i}") for i in range(2)
    ]
    fields = [f.with_type(target_type) if f.name == "target_id" else f for f in contract]
    if isinstance(plot_ids[0], float):
        fields = [f.with_type(pa.float64()) if f.name == "plot_id" else f for f in fields]
    meta = {b"sensor_id": sensor.encode(), b"scan": b"0"}
    arrays = [pa.array([p.get(f.name) for p in plots], f.type) for f in fields]
    table = pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=meta))
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def test_an_arrow_scans_text_is_taken_in_each_of_arrows_string_types(served):
    """A feed that writes its Arrow scans with pandas or polars gives its target_id as
    large_string, string_view or a dictionary: each is text, taken as string (its plots come
    back with their target_id); a binary column is `wrong_type`. Before, only string was."""
    c, t = served, time.time()
    sensors = {f"A{i}": text for i, text in enumerate(TEXT.values())}
    for sensor, text in sensors.items():
        c.session.put(f"{ROOT}/radar_scan/{sensor}", _arrow_scan(sensor, t, text), encoding=ARROW)
    c.session.put(f"{ROOT}/radar_scan/B", _arrow_scan("B", t, pa.binary()), encoding=ARROW)

    def back() -> dict[str, pa.Table]:
        return {key.rsplit("/", 1)[1]: table for key, table in c.got["corrected_scan"]}

    def refused() -> list[dict[str, Any]]:
        return [r for s in [*sensors, "B"] for r in c.refused(f"radar_scan/{s}")]

    assert c.wait(lambda: sensors.keys() <= back().keys() and bool(refused()))
    assert [(r["key"], r["reason"]) for r in refused()] == [(f"{ROOT}/radar_scan/B", "wrong_type")]
    for sensor in sensors:
        assert back()[sensor].column("target_id").to_pylist() == ["X0", "X1"], sensor


def _published_keys() -> list[re.Pattern[str]]:
    """The key column of README's table under "Streaming over Zenoh", as patterns ({x}: one
    chunk; {a|b}: a or b)."""
    readme = (SCHEMAS.parent / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Streaming over Zenoh", 1)[1].split("\n#", 1)[0]
    patterns = []
    for key in re.findall(r"^\| `(.+?)` \|", section, re.M):
        either = key.replace(r"\|", "|")  # (escaped in the table)
        chunks = [
            "[^/]+" if re.fullmatch(r"\{\w+\}", c) else f"({c.strip('{}')})"  # {a|b}: a or b
            for c in either.split("/")
        ]
        patterns.append(re.compile("/".join([ROOT, *chunks])))
    return patterns


def test_every_key_a_client_sees_is_in_the_published_table(served):
    """What a client subscribed to everything and asking for every liveliness token gets (a
    per-plot feed's corrections, the Rejection of the probe, the correction's tokens and its
    sensor's): each key is one of README's table."""
    c, t = served, time.time()
    seen: list[str] = []
    everything = c.session.declare_subscriber(f"{ROOT}/**", lambda s: seen.append(str(s.key_expr)))
    c.put("radar/R1", _plot(0, 0, t, (20_000.0, 0.5, 0.1)), "RadarPlot")
    c.put("radar/R1", _plot(1, 0, t + PERIOD_S, (20_000.0, 0.5, 0.1)), "RadarPlot")
    assert c.wait(lambda: any(p["sensor_id"] == "R1" for p in c.got["corrected"]))
    alive: list[str] = []
    deadline = time.monotonic() + TIMEOUT_S
    while not any(k.endswith("/R1") for k in alive):
        assert time.monotonic() < deadline, alive
        alive = [str(r.ok.key_expr) for r in c.session.liveliness().get(f"{ROOT}/**") if r.ok]
    everything.undeclare()
    patterns = _published_keys()
    assert len(patterns) >= 12
    unknown = {k for k in [*seen, *alive] if "/@" not in k}
    unknown = {k for k in unknown if not any(p.fullmatch(k) for p in patterns)}
    assert unknown == set()


# WGS-84, written here from its definition (the contract's frame for geodetic fixes and sites)
_A, _F = 6378137.0, 1 / 298.257223563
_E2 = _F * (2 - _F)


def _ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = _A / math.sqrt(1 - _E2 * math.sin(lat) ** 2)
    return (
        (n + alt_m) * math.cos(lat) * math.cos(lon),
        (n + alt_m) * math.cos(lat) * math.sin(lon),
        (n * (1 - _E2) + alt_m) * math.sin(lat),
    )


def _geodetic_of_enu(site: tuple[float, float, float], enu: tuple[float, float, float]):
    """(lat_deg, lon_deg, alt_m) of a point east, north and up of a geodetic site, m (the ECEF
    offset of the site's east-north-up axes, then Bowring's iteration back)."""
    lat, lon = math.radians(site[0]), math.radians(site[1])
    e, n, u = enu
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    x0, y0, z0 = _ecef(*site)
    x = x0 - so * e - sl * co * n + cl * co * u
    y = y0 + co * e - sl * so * n + cl * so * u
    z = z0 + cl * n + sl * u
    p, lon_out = math.hypot(x, y), math.atan2(y, x)
    phi = math.atan2(z, p * (1 - _E2))
    for _ in range(10):
        nn = _A / math.sqrt(1 - _E2 * math.sin(phi) ** 2)
        h = p / math.cos(phi) - nn
        phi = math.atan2(z, p * (1 - _E2 * nn / (nn + h)))
    return math.degrees(phi), math.degrees(lon_out), h


def test_a_geodetic_radar_and_reference_find_the_radars_bias(client):
    """A 3-D radar given only geodetically (`geodetic_sites`) and a reference whose GPS is
    WGS-84 (lat_deg, lon_deg, alt_m, sigma_z_m): its plots measured in the site's own
    east-north-up frame (bearing counter-clockwise from east) with BIAS added. The state's bias
    is BIAS, and the other plot of each scan comes back `corrected`, less it."""
    site = (64.0, -22.0, 50.0)
    settings = CorrectionSettings(references=["G1"], geodetic_sites={"R1": site})
    enu = (20_000.0, 15_000.0, 6_000.0)
    lat, lon, alt = _geodetic_of_enu(site, enu)
    ground = math.hypot(enu[0], enu[1])
    true = (math.hypot(ground, enu[2]), math.atan2(enu[1], enu[0]), math.atan2(enu[2], ground))
    seen = (true[0] + BIAS[0], true[1] + BIAS[1], true[2] + BIAS[2])
    other = (seen[0] - 1000.0, seen[1], seen[2])
    t0 = time.time() - PERIOD_S * SCANS
    with running(CorrectionService(settings, client)):
        c = Client(client.connect[0])
        try:
            for k in range(SCANS + 1):
                t = t0 + PERIOD_S * k
                fix = {"target_id": "G1", "t_s": t, "lat_deg": lat, "lon_deg": lon, "alt_m": alt}
                c.put("gps/G1", {**fix, "sigma_m": 2.0, "sigma_z_m": 4.0}, "GpsFix")
                c.put("radar/R1", _plot(k, 0, t, seen, target_id="G1"), "RadarPlot")
                c.put("radar/R1", _plot(k, 1, t, other), "RadarPlot")
            assert c.wait(lambda: {p["scan"] for p in c.got["corrected"]} >= set(range(SCANS)))
            (reply,) = list(c.session.get(f"{ROOT}/state/R1", timeout=5.0))
            assert reply.ok is not None, reply.err
            state = json.loads(reply.ok.payload.to_bytes())
        finally:
            c.session.close()
    assert list(_validator("BiasState").iter_errors(state)) == []
    bias = (state["range_m"], state["bearing_rad"], state["elevation_rad"])
    assert bias == pytest.approx(BIAS, abs=1e-6)
    assert state["samples"] >= SCANS
    for p in c.got["corrected"]:
        assert p["status"] == "corrected" and p["plot_id"] == 1
        z = (p["range_m"], p["bearing_rad"], p["elevation_rad"])
        assert z == pytest.approx((true[0] - 1000.0, true[1], true[2]), abs=1e-6)


def test_an_arrow_scans_integer_column_as_floats(served):
    """README: an integer column may come as floats whose every value is whole (pandas makes
    them); one value the cast cannot keep refuses the scan whole, `wrong_type`."""
    c, t = served, time.time()
    c.session.put(
        f"{ROOT}/radar_scan/W", _arrow_scan("W", t, pa.string(), (0.0, 1.0)), encoding=ARROW
    )
    c.session.put(
        f"{ROOT}/radar_scan/H", _arrow_scan("H", t, pa.string(), (0.5, 1.0)), encoding=ARROW
    )
    assert c.wait(lambda: bool(c.got["corrected_scan"]) and bool(c.refused("radar_scan/H")))
    ((key, table),) = c.got["corrected_scan"]
    assert key == f"{ROOT}/corrected_scan/W"
    assert table.column("plot_id").to_pylist() == [0, 1]
    assert table.schema.field("plot_id").type == pa.int64()
    assert [r["reason"] for r in c.refused("radar_scan/H")] == ["wrong_type"]


def test_a_remote_reader_gets_the_cached_past_through_the_shipped_acl(secured):  # noqa: F811
    """README ("Recovery"): zenoh.ext's advanced subscriber with history gets the cached past.
    Under the shipped router config and ACL, as the deployment's read-only `remote` identity,
    with plain zenoh: correction-a's corrections published before the reader came are its
    history; a put of its own, a queryable on state/R1 and a forged token get nowhere."""
    from zenoh import ext as zx

    from errxfer.schemas.messages import BiasState
    from errxfer.services.bus.node import Node

    passwords = secured.deployed.passwords
    marks = [b'{"n": %d}' % i for i in range(3)]
    with Node(secured.client("correction-a"), "correction", "a") as correction:
        for mark in marks:
            correction.publish_raw(f"{ROOT}/corrected/R1", mark, "application/json;CorrectedPlot")
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([secured.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        auth = {"user": "remote", "password": passwords["remote"]}
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
        got: list[bytes] = []
        arrived = threading.Condition()

        def on(sample: zenoh.Sample) -> None:
            with arrived:
                got.append(sample.payload.to_bytes())
                arrived.notify_all()

        with zenoh.open(conf) as session:
            history = zx.HistoryConfig(detect_late_publishers=True)
            sub = zx.declare_advanced_subscriber(
                session, f"{ROOT}/corrected/**", on, history=history
            )
            with arrived:
                assert arrived.wait_for(lambda: len(got) >= len(marks), TIMEOUT_S), got
            assert got == marks
            # what the reader may not do: write, answer for a sensor, say a service is alive
            queryable = session.declare_queryable(
                f"{ROOT}/state/R1", lambda q: q.reply(q.key_expr, b"forged")
            )
            token = session.liveliness().declare_token(f"{ROOT}/alive/correction/x")
            state = BiasState(
                sensor_id="R1",
                calibrator="cumulative",
                range_m=1.0,
                bearing_rad=0.0,
                variance_range_m2=1.0,
                variance_bearing_rad2=1e-8,
                samples=1,
            )
            correction.answer(f"{ROOT}/state/*", lambda: {f"{ROOT}/state/R1": state})
            with Node(secured.client("tracker"), "tracker") as tracker:
                replies: list[tuple[str, bytes]] = []
                deadline = time.monotonic() + TIMEOUT_S
                while not replies and time.monotonic() < deadline:
                    replies = tracker.query_now(f"{ROOT}/state/R1", timeout_s=0.5)
                assert [json.loads(p)["range_m"] for _, p in replies] == [1.0]  # a's alone
                assert tracker.alive(f"{ROOT}/alive/correction/*") == []  # a declared none
            with zenoh.open(conf) as other:  # another reader: the put went nowhere
                seen: list[bytes] = []
                came = threading.Condition()

                def saw(sample: zenoh.Sample) -> None:
                    with came:
                        seen.append(sample.payload.to_bytes())
                        came.notify_all()

                watch = other.declare_subscriber(f"{ROOT}/corrected/**", saw)
                deadline = time.monotonic() + TIMEOUT_S
                with came:  # until the reader's subscription is in place
                    while b"fence" not in seen:
                        assert time.monotonic() < deadline
                        correction.publish_raw(f"{ROOT}/corrected/R1", b"fence", "application/json")
                        came.wait(0.1)
                session.put(f"{ROOT}/corrected/R1", b"forged")
                correction.publish_raw(f"{ROOT}/corrected/R1", b"last", "application/json")
                with came:  # the forged put, had it gone, before "last" or just after
                    assert came.wait_for(lambda: b"last" in seen, TIMEOUT_S)
                    came.wait_for(lambda: b"forged" in seen, 0.5)
                watch.undeclare()
            assert b"forged" not in seen
            token.undeclare()
            queryable.undeclare()
            sub.undeclare()
