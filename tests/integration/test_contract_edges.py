"""A client of the published contract at its edges, over real zenoh: plain zenoh and JSON on
the client's side (the service runs in a thread), the replies held to the checked-in JSON Schemas.

A radar's measurement may lie anywhere within its bounds (RadarPlot's `minimum`/`maximum`), and
its bias is whatever the radar has: the correction of a valid plot must be a valid CorrectedPlot
too, whatever the estimate subtracts from it."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pytest
import zenoh

from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from tests.integration.conftest import TIMEOUT_S, running

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas" / "json"
ROOT = "errxfer"
BIAS = (150.0, 0.002, -0.002)  # the radar's range (m), bearing and elevation (rad) offsets
TARGET = (30_000.0, 10_000.0, 5_000.0)  # the reference, still, m
PERIOD_S = 4.0
SCANS = 5


def _validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads((SCHEMAS / f"{name}.json").read_text()))


class Client:
    """A plain zenoh client: puts JSON, records what comes back on corrected/ and rejected/."""

    def __init__(self, endpoint: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.got: dict[str, list[dict[str, Any]]] = {"corrected": [], "rejected": []}
        self.changed = threading.Condition()
        self.subscribers = [  # kept: a subscriber dropped is undeclared
            self.session.declare_subscriber(f"{ROOT}/{kind}/**", self._on) for kind in self.got
        ]

    def _on(self, sample: zenoh.Sample) -> None:
        kind = str(sample.key_expr).split("/")[1]
        with self.changed:
            self.got[kind].append(json.loads(sample.payload.to_bytes()))
            self.changed.notify_all()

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
def calibrated(client):
    """A correction of a 3-D radar R1 at the origin, calibrated by SCANS scans of the reference
    T1 (its GPS at each scan's time, its plot offset by BIAS, without noise); yields the client
    and the next scan's number and time, a scan that stays open until the client sends the one
    after it."""
    settings = CorrectionSettings(references=["T1"], sites={"R1": (0.0, 0.0, 0.0)})
    endpoint = client.connect[0]
    t0 = time.time() - PERIOD_S * SCANS  # t_s near the wall clock (Unix time, s)
    with running(CorrectionService(settings, client)):
        c = Client(endpoint)
        try:
            probe = {"sensor_id": "probe"}  # answered once the correction and we are subscribed
            deadline = time.monotonic() + TIMEOUT_S
            while not c.got["rejected"]:
                assert time.monotonic() < deadline, "no Rejection of a bad plot"
                c.put("radar/probe", probe, "RadarPlot")
                c.wait(lambda: bool(c.got["rejected"]), 0.5)
            for k in range(SCANS):
                _reference(c, k, t0 + PERIOD_S * k)
            yield c, SCANS, t0 + PERIOD_S * SCANS
        finally:
            c.session.close()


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

    def refused() -> list[dict[str, Any]]:
        return [r for r in c.got["rejected"] if r["key"] == f"{ROOT}/radar/R1"]

    assert c.wait(lambda: ids <= back().keys() or bool(refused()))
    assert refused() == []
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
