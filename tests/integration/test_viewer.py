"""The viewer's recording, read back: entities mirror the keys and hold the streamed values."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from errxfer.schemas import GpsFix, RadarPlot, Scenario, TruthState
from errxfer.services.core.geometry import polar_to_cartesian
from errxfer.services.demo import run_demo
from errxfer.services.simulator.feed import feed
from errxfer.services.viewer.service import ViewerSettings
from tests.offline import offline_corrections

SCENARIO = Scenario.model_validate({"steps": 40, "bias": {"range_m": 50.0, "bearing_rad": 0.001}})
SEED = 6


def read(path: Path) -> dict[str, dict[str, list]]:
    """entity -> column -> values, in time order, from an .rrd file."""
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        if "t" not in batch.schema.names:
            continue
        t = batch.column("t").cast("int64").to_pylist()
        for name in batch.schema.names:
            if ":" in name:
                for ti, v in zip(t, batch.column(name).to_pylist(), strict=True):
                    out[str(chunk.entity_path).lstrip("/")][name].append((ti, v))
    for columns in out.values():
        for name in columns:
            columns[name].sort(key=lambda tv: tv[0])
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "demo.rrd"
    result = run_demo(SCENARIO, seed=SEED, speed=None, viewer=ViewerSettings(save=path))
    assert result.drained
    return path, result, read(path)


def test_entities_mirror_the_keys(recording):
    _, _, data = recording
    for entity in [
        "world/radar/R1",
        "world/gps/T1",
        "world/truth/T1",
        "world/truth/T2",
        "world/corrected/R1",
        "world/tracks/R1/raw/T2",
        "world/tracks/R1/raw/T2/trail",
        "world/tracks/R1/corrected/T2",
        "metrics/rmse/T2/raw",
        "metrics/rmse/T2/corrected",
        "metrics/rmse/T2/kf_raw",
        "metrics/rmse/T2/kf_corrected",
        "metrics/rmse/T1/raw",
        "bias/R1/range_m",
        "bias/R1/range_m_sigma",
        "bias/R1/bearing_rad",
        "bias/R1/bearing_rad_sigma",
        "log/events",
    ]:
        assert entity in data, entity


def _truth_rmse(estimates: list[tuple[float, np.ndarray]], truth: dict[float, np.ndarray]) -> float:
    return float(np.sqrt(np.mean([np.sum((xy - truth[t]) ** 2) for t, xy in estimates])))


def test_rmse_is_the_rmse_of_the_streamed_values_against_truth(recording):
    _, result, data = recording
    messages = feed(SCENARIO, SEED)
    truth = {
        m.t_s: np.array([m.x_m, m.y_m])
        for m in messages
        if isinstance(m, TruthState) and m.target_id == "T2"
    }
    raw = [
        (m.t_s, polar_to_cartesian(m.range_m, m.bearing_rad))
        for m in messages
        if isinstance(m, RadarPlot) and m.target_id == "T2"
    ]
    plots = {(m.sensor_id, m.scan, m.plot_id): m for m in messages if isinstance(m, RadarPlot)}
    corrected = [
        (plots[k].t_s, polar_to_cartesian(*z))
        for k, (z, _, _) in offline_corrections(SCENARIO, messages).items()
    ]
    logged = {
        est: data[f"metrics/rmse/T2/{est}"]["Scalars:scalars"][-1][1][0]
        for est in ("raw", "corrected")
    }
    assert logged["raw"] == pytest.approx(_truth_rmse(raw, truth), rel=1e-9)
    assert logged["corrected"] == pytest.approx(_truth_rmse(corrected, truth), rel=1e-9)
    assert result.rmse_position_m["corrected"] == pytest.approx(logged["corrected"], rel=1e-12)
    assert logged["corrected"] < 0.6 * logged["raw"]


def test_the_map_holds_every_corrected_plot(recording):
    _, _, data = recording
    messages = feed(SCENARIO, SEED)
    want = sorted(
        tuple(polar_to_cartesian(*z))
        for z, _, _ in offline_corrections(SCENARIO, messages).values()
    )
    logged = sorted(
        tuple(p) for _, batch in data["world/corrected/R1"]["Points2D:positions"] for p in batch
    )
    assert len(logged) == len(want) == SCENARIO.steps
    np.testing.assert_allclose(logged, want, rtol=1e-6)  # Points2D are float32


def test_bias_and_events_are_logged(recording):
    _, result, data = recording
    final = result.bias["R1"]
    value = data["bias/R1/range_m"]["Scalars:scalars"][-1][1][0]
    sigma = data["bias/R1/range_m_sigma"]["Scalars:scalars"][-1][1][0]
    assert 0 < sigma < 100.0
    assert abs(value - final.range_m) <= 3 * sigma
    assert abs(value - 50.0) <= 4 * sigma
    texts = [t for _, batch in data["log/events"]["TextLog:text"] for t in batch]
    assert any(t.startswith("R1: start -> uncorrected") for t in texts)
    assert any("uncorrected -> corrected" in t for t in texts)


def test_rerun_verifies_the_recording(recording):
    path, _, _ = recording
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    assert exe is not None
    done = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr


def test_serve_web_binds_to_localhost_and_serves_the_viewer(client):
    import socket
    import urllib.request

    from errxfer.services.demo import free_endpoint
    from errxfer.services.viewer.service import ViewerService
    from tests.integration.conftest import running

    web, grpc = (int(free_endpoint().rsplit(":", 1)[1]) for _ in range(2))
    viewer = ViewerService(ViewerSettings(serve_web=True, web_port=web, grpc_port=grpc), client)
    with running(viewer):
        assert viewer.web_url is not None
        assert viewer.web_url.startswith(
            f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1"
        )
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5) as page:
            assert page.status == 200
        assert viewer._web is not None
        web_process = viewer._web
    assert web_process.wait(timeout=10) is not None  # stopped with the viewer
    for port in (web, grpc):  # and the real server behind the `rerun` wrapper with it
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))


def test_a_geodetic_scenario_s_fixes_are_drawn_where_its_local_twin_puts_them(tmp_path):
    """The demo's viewer takes the scenario's map origin: its WGS-84 fixes are drawn, not refused
    (`no_origin`), at the local fixes the same scenario without an origin streams."""
    local = Scenario.model_validate(
        {"steps": 15, "sensors": [{"id": "R1", "site": {"x_m": 2000.0, "y_m": -1000.0}}]}
    )
    geodetic = local.model_copy(
        update={"feed": local.feed.model_copy(update={"gps_origin": (48.0, 11.0, 500.0)})}
    )
    path = tmp_path / "geodetic.rrd"
    result = run_demo(geodetic, seed=SEED, speed=None, viewer=ViewerSettings(save=path))
    assert result.drained
    assert result.rejected == 0
    want = sorted((m.x_m or 0.0, m.y_m or 0.0) for m in feed(local, SEED) if isinstance(m, GpsFix))
    logged = sorted(
        tuple(p) for _, batch in read(path)["world/gps/T1"]["Points2D:positions"] for p in batch
    )
    assert len(logged) == len(want) > 10
    np.testing.assert_allclose(logged, want, rtol=1e-6)  # Points2D are float32
