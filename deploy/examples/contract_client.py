"""A feed and a subscriber written from errxfer's published contract alone: the README, the JSON
Schemas in schemas/json and the Arrow schemas in schemas/arrow; plain zenoh, json, pyarrow and
jsonschema, no errxfer import. Against a running correction:

    errxfer router --listen tcp/127.0.0.1:7447
    errxfer correct --connect tcp/127.0.0.1:7447 --reference T1 --reference T9 \\
        --site R1=0,0 --site R2=2000,0 --site R3=0,2000 --site R4=-2000,0
    python deploy/examples/contract_client.py tcp/127.0.0.1:7447

It streams scans of four 2-D radars, each in one of the feed forms (R1 a plot per message on
radar/R1, R2 row-wise `RadarScan`, R3 columnar JSON, R4 Arrow) with the GPS of two references,
then the mistakes a client makes (each with the Rejection reason it should get, or none), and
checks what comes back: every message against its schema file and its zenoh encoding, the
corrected outputs of each form, that raw = corrected + systematic + random, the Rejections, a
Loss, the Quality and the `state/{sensor}` queryable's BiasState. It prints a JSON summary on
stdout; exit status 0 when nothing broke the contract.
"""

from __future__ import annotations

import json
import math
import random
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import pyarrow as pa
import zenoh

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"
ROOT = "errxfer"
ARROW = "application/vnd.apache.arrow.stream"
SITES = {"R1": (0.0, 0.0), "R2": (2000.0, 0.0), "R3": (0.0, 2000.0), "R4": (-2000.0, 0.0)}
REFERENCES = ("T1", "T9")
TARGETS = {  # start (x, y) m and velocity m/s in the common frame; the references first
    "T1": ((30_000.0, 10_000.0), (-100.0, 50.0)),
    "T9": ((20_000.0, -15_000.0), (80.0, 60.0)),
    "T2": ((35_000.0, -5_000.0), (-150.0, 0.0)),
    "T3": ((25_000.0, 3_000.0), (0.0, 120.0)),
}
BIAS = (150.0, 0.002)  # the radars' range (m) and bearing (rad) offsets
SIGMA = (20.0, 0.0005)
PERIOD_S = 4.0
SCANS = 8
SKIPPED = SCANS + 1  # R3 skips this scan: the correction announces it as a Loss
TIMEOUT_S = 30.0
OUTPUTS = {  # key chunk -> the schema of its JSON
    "corrected": "CorrectedPlot",
    "corrected_scan": None,  # CorrectedScan, CorrectedScanColumns or Arrow, as the scan came
    "rejected": "Rejection",
    "missed": "Loss",
    "quality": "Quality",
}


class Client:
    """A zenoh session that feeds radar plots and GPS fixes and records, validated, what the
    correction sends back."""

    def __init__(self, endpoint: str, schemas: Path) -> None:
        self.validators = {
            p.stem: jsonschema.Draft202012Validator(json.loads(p.read_text()))
            for p in (schemas / "json").glob("*.json")
        }
        self.arrow = {
            p.stem: pa.ipc.read_schema(pa.memory_map(str(p)))
            for p in (schemas / "arrow").glob("*.arrow")
        }
        self.problems: list[str] = []
        self.got: dict[str, list[tuple[str, Any]]] = {k: [] for k in OUTPUTS}
        self.changed = threading.Condition()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = open_session(conf)
        self.subscribers = [  # kept: a subscriber dropped is undeclared
            self.session.declare_subscriber(f"{ROOT}/{k}/**", self._on_sample) for k in OUTPUTS
        ]
        self.rng = random.Random(7)

    def close(self) -> None:
        self.session.close()

    # what comes back ---------------------------------------------------------------------
    def problem(self, text: str) -> None:
        with self.changed:
            self.problems.append(text)

    def validate(self, name: str, doc: Any, where: str) -> None:
        for error in self.validators[name].iter_errors(doc):
            self.problem(f"{where}: not a valid {name}: {error.message[:200]}")
            return

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, encoding = str(sample.key_expr), str(sample.encoding)
        kind, payload = key.split("/")[1], sample.payload.to_bytes()
        try:
            if kind == "corrected_scan" and encoding == ARROW:
                doc: Any = self._arrow_scan(key, payload)
            else:
                name = OUTPUTS[kind] or encoding.partition(";")[2]
                if encoding != f"application/json;{name}" or name not in self.validators:
                    self.problem(f"{key}: encoding {encoding!r}")
                doc = json.loads(payload)
                self.validate(name, doc, key)
        except Exception as exc:  # a subscriber never dies of what it is sent
            self.problem(f"{key}: {exc!r}")
            return
        with self.changed:
            self.got[kind].append((key, doc))
            self.changed.notify_all()

    def _arrow_scan(self, key: str, payload: bytes) -> dict[str, Any]:
        """A CorrectedScanColumns Arrow stream, checked against the .arrow file: every column
        it has is the file's (same type and nullability, in its order), none the file requires
        is missing, sensor_id and scan in the metadata. Returned as the columnar JSON would be."""
        table = pa.ipc.open_stream(payload).read_all()
        want = self.arrow["CorrectedScanColumns"]
        names = table.schema.names
        if names != [n for n in want.names if n in names]:
            self.problem(f"{key}: Arrow columns {names} are not the file's, in its order")
        for field in want:
            if field.name not in names:
                if not field.nullable:
                    self.problem(f"{key}: Arrow column {field.name} missing")
                continue
            got = table.schema.field(field.name)
            if (got.type, got.nullable) != (field.type, field.nullable):
                self.problem(f"{key}: Arrow column {field.name} is {got.type}, not {field.type}")
        meta = table.schema.metadata or {}
        for k, v in (want.metadata or {}).items():
            if meta.get(k) != v:
                self.problem(f"{key}: Arrow metadata {k!r} is {meta.get(k)!r}, not {v!r}")
        doc: dict[str, Any] = {"sensor_id": meta[b"sensor_id"].decode()}
        doc["scan"] = int(meta[b"scan"].decode())
        doc.update(table.to_pydict())
        return doc

    def wait(self, done: Any, timeout_s: float = TIMEOUT_S) -> bool:
        """Wait until done() holds (checked as messages arrive)."""
        with self.changed:
            return self.changed.wait_for(done, timeout_s)

    def rejections(self, key: str) -> list[dict[str, Any]]:
        return [r for _, r in self.got["rejected"] if r["key"] == f"{ROOT}/{key}"]

    def plots_out(self, sensor: str) -> dict[tuple[int, int], dict[str, Any]]:
        """Every corrected plot of a sensor, by (scan, plot_id), from whichever output."""
        out = {
            (p["scan"], p["plot_id"]): p for key, p in self.got["corrected"] if key.endswith(sensor)
        }
        for key, doc in self.got["corrected_scan"]:
            if not key.endswith(f"/{sensor}"):
                continue
            rows = doc["plots"] if "plots" in doc else _rows(doc)
            out.update({(r["scan"], r["plot_id"]): r for r in rows})
        return out

    # the feed --------------------------------------------------------------------------------
    def put(self, key: str, payload: bytes | str | dict[str, Any], encoding: str | None) -> None:
        if isinstance(payload, dict):
            payload = json.dumps(payload)
        self.session.put(f"{ROOT}/{key}", payload, encoding=encoding)

    def plot(self, sensor: str, scan: int, plot_id: int, target: str, t: float) -> dict[str, Any]:
        """A RadarPlot of the target: polar about the sensor's site, with the bias and noise."""
        (x, y), (sx, sy) = position(target, t), SITES[sensor]
        bearing = math.atan2(y - sy, x - sx) + BIAS[1] + self.rng.gauss(0.0, SIGMA[1])
        return {
            "sensor_id": sensor,
            "scan": scan,
            "plot_id": plot_id,
            "t_s": t,
            "target_id": target,
            "range_m": math.hypot(x - sx, y - sy) + BIAS[0] + self.rng.gauss(0.0, SIGMA[0]),
            "bearing_rad": math.atan2(math.sin(bearing), math.cos(bearing)),
            "sigma_range_m": SIGMA[0],
            "sigma_bearing_rad": SIGMA[1],
        }

    def gps(self, t: float) -> None:
        """Each reference's fix at t, before the plots it registers (a fix at the plot's time
        is used as it is; otherwise the two around it, within 1 s)."""
        for target in REFERENCES:
            x, y = position(target, t)
            fix = {"target_id": target, "t_s": t, "x_m": x, "y_m": y, "sigma_m": 3.0}
            self.validate("GpsFix", fix, "the feed's own fix")
            self.put(f"gps/{target}", fix, "application/json;GpsFix")

    def scan(self, sensor: str, scan: int, t: float) -> list[dict[str, Any]]:
        """A scan of the sensor in its form; returns its plots, as RadarPlots."""
        plots = [self.plot(sensor, scan, i, tg, t) for i, tg in enumerate(TARGETS)]
        if sensor == "R1":  # a plot per message, the references' first
            for p in plots:
                self.validate("RadarPlot", p, "the feed's own plot")
                self.put("radar/R1", p, "application/json;RadarPlot")
        elif sensor == "R2":  # rows
            doc = {"sensor_id": sensor, "scan": scan, "plots": plots}
            self.validate("RadarScan", doc, "the feed's own scan")
            self.put(f"radar_scan/{sensor}", doc, "application/json;RadarScan")
        elif sensor == "R3":  # columnar JSON, schema_version left to its default
            doc = {"sensor_id": sensor, "scan": scan, **columns(plots)}
            self.validate("RadarScanColumns", doc, "the feed's own scan")
            self.put(f"radar_scan/{sensor}", doc, "application/json;RadarScanColumns")
        else:  # Arrow: every column of the .arrow file, a 2-D radar's elevation all null;
            # every other scan written as two record batches (read as one scan)
            payload = self.arrow_scan(sensor, scan, plots, batch_rows=2 if scan % 2 else None)
            self.put(f"radar_scan/{sensor}", payload, ARROW)
        return plots

    def arrow_scan(
        self, sensor: str, scan: int, plots: list[dict[str, Any]], batch_rows: int | None
    ) -> bytes:
        schema = self.arrow["RadarScanColumns"]
        cols = columns(plots)
        arrays = [pa.array(cols.get(f.name, [None] * len(plots)), f.type) for f in schema]
        meta = {**(schema.metadata or {}), b"sensor_id": sensor.encode(), b"scan": b"%d" % scan}
        table = pa.Table.from_arrays(arrays, schema=schema.with_metadata(meta))
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, table.schema) as writer:
            for batch in table.to_batches(max_chunksize=batch_rows):
                writer.write_batch(batch)
        return sink.getvalue().to_pybytes()


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """zenoh.open, retried while the router is not up yet (a client's open fails at once)."""
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def position(target: str, t: float) -> tuple[float, float]:
    (x, y), (vx, vy) = TARGETS[target]
    return x + vx * (t - T0), y + vy * (t - T0)


T0 = time.time() - PERIOD_S * SCANS  # the last scan near now: t_s must be near the wall clock


def columns(plots: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """The columns of a scan's plots: one list per RadarPlot field but sensor_id and scan."""
    return {k: [p.get(k) for p in plots] for k in plots[0] if k not in ("sensor_id", "scan")}


def _rows(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of a columnar scan (JSON, or Arrow read as such)."""
    names = [k for k in doc if k not in ("schema_version", "sensor_id", "scan")]
    n = len(doc["plot_id"])
    return [
        {"sensor_id": doc["sensor_id"], "scan": doc["scan"], **{k: doc[k][i] for k in names}}
        for i in range(n)
    ]


def mistakes(c: Client, scan: int, t: float) -> list[tuple[str, dict[str, Any] | bytes, Any]]:
    """What a client gets wrong on radar/R1, each with what it should get: a reason, or None
    (corrected). The references' plots go first."""
    base = c.plot("R1", scan, 0, "T2", t)
    ids = iter(range(10, 100))

    def plot(**change: Any) -> dict[str, Any]:
        p = {**base, "plot_id": next(ids), **change}
        return {k: v for k, v in p.items() if v is not ...}

    reversed_order = plot()
    return [
        ("an optional field left out", plot(target_id=...), None),
        ("the fields in another order", dict(reversed(list(reversed_order.items()))), None),
        ("an integer in a float field", plot(range_m=33_000), None),
        ("optional fields as null", plot(elevation_rad=None, altitude_m=None), None),
        ("schema_version given", plot(schema_version=1), None),
        ("a float in an integer field", plot(plot_id=50.0), "wrong_type"),
        ("a string for a number", plot(scan=str(scan)), "wrong_type"),
        ("an extra field", plot(snr_db=12.0), "unknown_field"),
        ("a version from the future", plot(schema_version=2), "unknown_schema_version"),
        ("a bearing in degrees", plot(bearing_rad=200.0), "out_of_range"),
        ("a required field left out", plot(sigma_range_m=...), "missing_field"),
        ("elevation without its sigma", plot(elevation_rad=0.1), "schema"),
        ("another sensor's plot", plot(sensor_id="R9"), "key_mismatch"),
        ("not JSON", b"\x00garbage", "invalid_json"),
    ]


def run(c: Client) -> dict[str, Any]:
    # the correction's subscription and ours are in place once a bad plot is answered
    deadline = time.monotonic() + TIMEOUT_S
    while not c.rejections("radar/probe"):
        if time.monotonic() > deadline:
            raise SystemExit("no Rejection of a bad plot: is errxfer correct running?")
        c.put("radar/probe", {"sensor_id": "probe"}, "application/json;RadarPlot")
        c.wait(lambda: bool(c.rejections("radar/probe")), 0.5)
    sent: dict[tuple[str, int, int], dict[str, Any]] = {}
    for k in range(SCANS):
        t = T0 + PERIOD_S * k
        c.gps(t)
        for sensor in SITES:
            for p in c.scan(sensor, k, t):
                sent[(sensor, k, p["plot_id"])] = p
    every = {s: {(k, i) for (s2, k, i) in sent if s2 == s} for s in SITES}
    # with two references, each reference's plot comes back too, from the other
    if not c.wait(lambda: all(every[s] <= c.plots_out(s).keys() for s in SITES)):
        counts = {s: len(c.plots_out(s)) for s in SITES}
        c.problem(f"not every plot came back: {counts}")

    # the mistakes, on R1's next scan; R3 skips a scan (a Loss)
    k = SCANS
    t = T0 + PERIOD_S * k
    c.gps(t)
    for i, target in enumerate(REFERENCES):
        c.put("radar/R1", c.plot("R1", k, i, target, t), "application/json;RadarPlot")
    cases = mistakes(c, k, t)
    before = len(c.rejections("radar/R1"))
    for _, payload, _ in cases:
        c.put("radar/R1", payload, "application/json;RadarPlot")
    c.scan("R3", SKIPPED, t)
    # a row-wise scan with one bad plot: that plot refused alone, the others corrected
    rows = [c.plot("R2", k, i, target, t) for i, target in enumerate(TARGETS)]
    rows[-1]["bearing_rad"] = 200.0
    c.put(
        "radar_scan/R2", {"sensor_id": "R2", "scan": k, "plots": rows}, "application/json;RadarScan"
    )
    kept = {(k, i) for i in range(len(rows) - 1)}
    n_bad = sum(1 for *_, reason in cases if reason is not None)
    good = {(k, p["plot_id"]) for _, p, reason in cases if reason is None and isinstance(p, dict)}
    c.wait(
        lambda: (
            len(c.rejections("radar/R1")) >= before + n_bad
            and good <= c.plots_out("R1").keys()
            and bool(c.got["missed"])
            and bool(c.rejections("radar_scan/R2"))
            and kept <= c.plots_out("R2").keys()
        )
    )
    bad_row = {
        "rejected": [r["reason"] for r in c.rejections("radar_scan/R2")],
        "kept": len(kept & c.plots_out("R2").keys()),
        "as rows": all("plots" in d for key, d in c.got["corrected_scan"] if key.endswith("/R2")),
    }
    if bad_row != {"rejected": ["out_of_range"], "kept": len(kept), "as rows": True}:
        c.problem(f"a row-wise scan with a bad plot: {bad_row}")
    answered = [r["reason"] for r in c.rejections("radar/R1")[before:]]
    out = c.plots_out("R1")
    verdicts = {}
    for name, payload, reason in cases:
        if reason is None and isinstance(payload, dict):
            got = out.get((k, payload["plot_id"]), {}).get("status")
            verdicts[name] = got
            if got != "corrected":
                c.problem(f"{name}: should be corrected, got {got}")
        else:
            verdicts[name] = reason if reason in answered else None
            if reason not in answered:
                c.problem(f"{name}: no Rejection {reason!r} (got {answered})")

    # raw = corrected + systematic + random, in every form
    worst = 0.0
    for sensor in SITES:
        for (scan, plot_id), p in c.plots_out(sensor).items():
            raw = sent.get((sensor, scan, plot_id))
            if raw is None:
                continue
            bearing = p["bearing_rad"] + p["systematic_bearing_rad"] + p["random_bearing_rad"]
            wrapped = math.remainder(bearing - raw["bearing_rad"], 2 * math.pi)
            worst = max(
                worst,
                abs(p["range_m"] + p["systematic_range_m"] + p["random_range_m"] - raw["range_m"]),
                abs(wrapped) * raw["range_m"],
            )
    if worst > 1e-6:
        c.problem(f"raw != corrected + systematic + random, by {worst} m")

    # the queryable: every sensor's BiasState, its bias near the radars' own
    states = {}
    for reply in c.session.get(f"{ROOT}/state/*", timeout=5.0):
        if reply.ok is None:
            c.problem(f"state query: {reply.err.payload.to_bytes()!r}")
            continue
        if str(reply.ok.encoding) != "application/json;BiasState":
            c.problem(f"{reply.ok.key_expr}: encoding {reply.ok.encoding}")
        state = json.loads(reply.ok.payload.to_bytes())
        c.validate("BiasState", state, str(reply.ok.key_expr))
        states[state["sensor_id"]] = state
        if abs(state["range_m"] - BIAS[0]) > 30 or abs(state["bearing_rad"] - BIAS[1]) > 1e-3:
            c.problem(f"{state['sensor_id']}: bias {state['range_m']}, {state['bearing_rad']}")
    if set(states) != set(SITES):
        c.problem(f"state of {sorted(states)}, not of {sorted(SITES)}")
    with c.changed:
        return {
            "problems": list(c.problems),
            "received": {k: len(v) for k, v in c.got.items()},
            "plots_out": {s: len(c.plots_out(s)) for s in SITES},
            "scan_messages": {
                s: sum(1 for key, _ in c.got["corrected_scan"] if key.endswith(f"/{s}"))
                for s in SITES
            },
            "statuses": sorted({p["status"] for s in SITES for p in c.plots_out(s).values()}),
            "mistakes": verdicts,
            "bad_row": bad_row,
            "losses": [m for _, m in c.got["missed"]],
            "quality": sorted({q["sensor_id"] for _, q in c.got["quality"]}),
            "states": {
                s: {"samples": v["samples"], "range_m": v["range_m"]} for s, v in states.items()
            },
            "worst_m": worst,
        }


def main(argv: list[str]) -> int:
    client = Client(argv[0] if argv else "tcp/127.0.0.1:7447", SCHEMAS)
    try:
        summary = run(client)
    finally:
        client.close()
    print(json.dumps(summary, indent=1), flush=True)
    return 1 if summary["problems"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
