"""Record, replay and import, over real zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from errxfer.schemas import CorrectedPlot, Scenario, codec
from errxfer.schemas.keys import Keys
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.recording import format as fmt
from errxfer.services.recording.service import RecorderService, replay
from errxfer.services.simulator.service import publish_feed
from tests.integration.conftest import TIMEOUT_S, running

KEYS = Keys()
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = Scenario.model_validate(
    {
        "steps": 40,
        "bias": {"range_m": 60.0, "bearing_rad": 0.0015},
        "correlation": {"rho": 0.9},
        "feed": {"clutter_per_scan": 1.0, "labelled": False},
        "targets": [
            {"id": "T1", "reference": True, "start_m": [20000, 30000], "velocity_mps": [-150, 0]},
            {"id": "T2", "start_m": [20000, 30500], "velocity_mps": [-150, 0]},
            {"id": "T3", "start_m": [19000, 31000], "velocity_mps": [-120, 30]},
        ],
    }
)


def errxfer_import(*args: str) -> subprocess.CompletedProcess[str]:
    """`errxfer import ARGS` as a process: its exit status, stdout and stderr."""
    cmd = [sys.executable, "-m", "errxfer", "import", *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)


def by_plot(payloads: list[bytes]) -> dict[tuple[int, int], bytes]:
    plots = [codec.decode(CorrectedPlot, p) for p in payloads]
    return {(p.scan, p.plot_id): raw for p, raw in zip(plots, payloads, strict=True)}


def test_replaying_a_recording_of_a_live_run_reproduces_its_corrected_stream(
    client, observe, tmp_path
):
    path = tmp_path / "live.jsonl"
    settings = CorrectionSettings.from_scenario(SCENARIO)
    stop = threading.Event()
    with path.open("w", encoding="utf-8") as out:
        recorder = RecorderService(out, client, stop)
        live = CorrectionService(settings, client)
        with running(recorder, live):
            counts = publish_feed(
                SCENARIO, 5, client, threading.Event(), speed=40.0, wait_for=("correction",)
            )
            plots = counts["radar"]
            assert live.wait_until(lambda: live.engine.idle(), TIMEOUT_S)
            n = live.counters["published.corrected"]
            assert recorder.wait_until(
                lambda: recorder.written >= sum(counts.values()) + n, TIMEOUT_S
            )
    _, records = fmt.read(path)
    recorded = [r for r in records if KEYS.parse(r.key) is not None]
    kinds = {KEYS.parse(r.key).kind for r in recorded}  # type: ignore[union-attr]
    assert {"radar", "gps", "truth", "corrected"} <= kinds
    original = by_plot([r.payload for r in recorded if r.key.startswith(KEYS.corrected(""))])
    assert len(original) == n > 0.6 * plots  # clutter is corrected too, bias_only or not

    watch = observe(KEYS.corrected("**"))
    again = CorrectionService(settings, client)
    with running(again):
        replayed = replay(path, client, threading.Event(), speed=40.0, wait_for=("correction",))
        assert set(replayed) == {"radar", "gps", "truth"}
        assert watch.wait_for(lambda s: len(s) >= n), f"{len(watch.samples)} of {n}"
    reproduced = by_plot([s.payload for s in watch.samples])
    assert reproduced.keys() == original.keys()
    assert reproduced == original  # byte for byte


def test_the_example_csv_feed_imports_and_replays_to_the_radar_s_biases(client, tmp_path):
    feed_dir = ROOT / "deploy" / "examples" / "feed"
    out = tmp_path / "feed.jsonl"
    done = errxfer_import(
        "--radar",
        str(feed_dir / "radar.csv"),
        "--gps",
        str(feed_dir / "gps.csv"),
        "--azimuth",
        "KEF=north_cw_deg",
        "--scan-period",
        "4",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    assert "270 plots and 357 GPS fixes" in done.stdout
    settings = CorrectionSettings(  # a recording of the past: off the service's clock
        references=["TFI101"],
        geodetic_sites={"KEF": (63.985, -22.605, 50.0)},
        max_clock_skew_s=None,
    )
    correction = CorrectionService(settings, client)
    with running(correction):
        replay(out, client, threading.Event(), speed=None, wait_for=("correction",))
        assert correction.wait_until(
            lambda: correction.counters["published.corrected"] >= 180, TIMEOUT_S
        )
    state = correction.engine.bias_state("KEF")
    assert state.range_m == pytest.approx(120.0, abs=20.0)  # ±3σ, σ 6.4 m
    assert state.bearing_rad == pytest.approx(0.004, abs=5e-4)
    assert state.elevation_rad == pytest.approx(-0.002, abs=5e-4)
    assert state.counters["corrected"] == 178  # scan 0 is before the first GPS fix


def test_a_bad_csv_row_is_reported_with_its_line_and_the_rest_kept(tmp_path):
    radar = tmp_path / "radar.csv"
    radar.write_text(
        "Time,range_m,azimuth,target\n"
        "0.0,30000,45.0,T1\n"
        "1.0,-5,45.0,T1\n"
        "2.0,30000,banana,T1\n"
        "3.0,30100,45.1,T1\n"
    )
    done = errxfer_import(
        "--radar",
        str(radar),
        "--sensor",
        "R1",
        "--azimuth",
        "north_cw_deg",
        "--scan-period",
        "1",
        "--sigma-range",
        "50",
        "--sigma-azimuth",
        "0.05",
        "--column",
        "time_s=Time",
        "--out",
        str(tmp_path / "out.jsonl"),
    )
    assert done.returncode == 1
    assert f"{radar}:3: range_m:" in done.stderr
    assert f"{radar}:4: 'azimuth' is not a number" in done.stderr
    _, records = fmt.read(tmp_path / "out.jsonl")
    plots = [json.loads(r.payload) for r in records]
    assert [p["scan"] for p in plots] == [0, 3]
    assert plots[0]["bearing_rad"] == pytest.approx(0.7853981633974483)  # 45° from north


def test_record_from_the_command_line_stops_after_its_count(client, router, tmp_path):
    out = tmp_path / "rec.jsonl"
    recorder = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "errxfer",
            "record",
            str(out),
            "--count",
            "25",
            "--connect",
            router,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        publish_feed(SCENARIO, 1, client, threading.Event(), speed=None, wait_for=("recorder",))
        _, err = recorder.communicate(timeout=TIMEOUT_S)
    finally:
        recorder.kill()
    assert recorder.returncode == 0, err
    root, records = fmt.read(out)
    assert root == "errxfer"
    assert len(list(records)) == 25


def test_the_example_feed_is_what_its_script_and_scenario_make(tmp_path):
    import runpy

    feed_dir = ROOT / "deploy" / "examples" / "feed"
    runpy.run_path(str(feed_dir / "make_example.py"))["main"](tmp_path)
    for name in ("radar.csv", "gps.csv"):
        assert (tmp_path / name).read_text() == (feed_dir / name).read_text(), name


def test_import_maps_the_radar_and_the_gps_file_s_headers_separately(tmp_path):
    """Two systems name the same column differently: `--radar-column` and `--gps-column` map
    each file's own, `--column` both."""
    from errxfer.services import cli

    radar, gps = tmp_path / "radar.csv", tmp_path / "gps.csv"
    radar.write_text("Time,Who,range_m,azimuth\n0.0,T1,30000,45.0\n1.0,T1,30100,45.5\n")
    gps.write_text("UTC,Who,x_m,y_m\n0.0,T1,21213.2,21213.2\n1.0,T1,21283.9,21142.5\n")
    code = cli.main(
        [
            "import",
            "--radar",
            str(radar),
            "--gps",
            str(gps),
            "--sensor",
            "R1",
            "--azimuth",
            "north_cw_deg",
            "--scan-period",
            "1",
            "--sigma-range",
            "50",
            "--sigma-azimuth",
            "0.05",
            "--gps-sigma",
            "2",
            "--column",
            "target=Who",
            "--radar-column",
            "time_s=Time",
            "--gps-column",
            "time_s=UTC",
            "--out",
            str(tmp_path / "out.jsonl"),
        ]
    )
    assert code == 0
    _, records = fmt.read(tmp_path / "out.jsonl")
    messages = [(r.key, json.loads(r.payload)) for r in records]
    fixes = [m for k, m in messages if k == KEYS.gps("T1")]
    plots = [m for k, m in messages if k == KEYS.radar("R1")]
    assert [f["t_s"] for f in fixes] == [0.0, 1.0]
    assert [p["t_s"] for p in plots] == [0.0, 1.0]
    assert {p["target_id"] for p in plots} == {f["target_id"] for f in fixes} == {"T1"}
    bad = cli.main(["import", "--gps-column", "azimuth=Az", "--out", str(tmp_path / "x.jsonl")])
    assert bad == 2  # not a GPS column


def test_tail_writes_each_sample_as_one_json_line_its_payload_decoded_when_json(client):
    """The tail's loop (services/recording/tail.py) on a real bus: a JSON payload comes out as
    JSON, any other as its text (undecodable bytes replaced), each with its key and encoding."""
    import io
    import time

    from errxfer.services.bus.node import Node
    from errxfer.services.recording.tail import tail

    out, stop, results = io.StringIO(), threading.Event(), []
    worker = threading.Thread(
        target=lambda: results.append(tail(client, "debug/**", out, stop, count=4)), daemon=True
    )
    worker.start()
    deadline = time.monotonic() + 30.0
    with Node(client, "feed") as node:
        while worker.is_alive() and time.monotonic() < deadline:
            node.publish_raw("errxfer/debug/a", b'{"x": [1, 2]}', "application/json")
            node.publish_raw("errxfer/debug/b", b"\xffnot json", "text/plain")
            worker.join(0.1)
    stop.set()
    worker.join(5.0)
    assert results and results[0].shown == 4
    lines = [json.loads(text) for text in out.getvalue().splitlines()]
    assert len(lines) == 4
    for line in lines:
        assert set(line) == {"key", "encoding", "t_recv", "payload"}
        if line["key"] == "errxfer/debug/a":
            assert line["payload"] == {"x": [1, 2]} and line["encoding"] == "application/json"
        else:
            assert line["key"] == "errxfer/debug/b"
            assert line["payload"] == "\ufffdnot json" and line["encoding"].startswith("text/plain")
