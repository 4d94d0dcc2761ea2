"""The viewer's recording, read back: entities mirror the keys and hold the streamed values."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from errxfer.schemas import GpsFix, RadarPlot, Scenario, TruthState
from errxfer.services.core.geometry import polar_to_cartesian
from errxfer.services.demo import run_demo
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.theory import floor_rmse_m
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


def read_static(path: Path) -> dict[str, dict[str, list]]:
    """entity -> column -> values of what was logged static (no timeline)."""
    out: dict[str, dict[str, list]] = defaultdict(dict)
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        if "t" in batch.schema.names:
            continue
        for name in batch.schema.names:
            if ":" in name:
                out[str(chunk.entity_path).lstrip("/")][name] = batch.column(name).to_pylist()[-1]
    return out


def read_views(path: Path) -> dict[str, dict[str, Any]]:
    """The fullest blueprint's views: name -> {kind, origin, and any bounds}. The layout only
    grows (views added, the map's bounds set once it is fitted), and the file lists its
    blueprints in no particular order: the fullest is the one with the most views, then the
    most bounds."""
    reader = RrdReader(str(path))
    views = [_views(reader, store) for store in reader.blueprints()]
    return max(views, key=lambda v: (len(v), sum(x["bounds"] is not None for x in v.values())))


def _views(reader: RrdReader, store) -> dict[str, dict[str, Any]]:
    views: dict[str, dict[str, Any]] = {}
    bounds: dict[str, Any] = {}
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        entity = str(chunk.entity_path)
        if "ViewBlueprint:display_name" in batch.schema.names:
            row = {n: batch.column(n).to_pylist()[-1][0] for n in batch.schema.names if ":" in n}
            views[entity] = row
        if "VisualBounds2D:range" in batch.schema.names:
            bounds[entity.rsplit("/", 1)[0]] = batch.column("VisualBounds2D:range").to_pylist()[-1][
                0
            ]
    return {
        str(v["ViewBlueprint:display_name"]): {
            "kind": v["ViewBlueprint:class_identifier"],
            "origin": v["ViewBlueprint:space_origin"],
            "bounds": bounds.get(e),
        }
        for e, v in views.items()
    }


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
        "metrics/rmse/T2/floor",
        "world/corrected/R1/ellipses",
        "bias/range_m/R1/estimate",
        "bias/range_m/R1/plus_sigma",
        "bias/range_m/R1/minus_sigma",
        "bias/range_m/R1/injected",
        "bias/bearing_mrad/R1/estimate",
        "bias/bearing_mrad/R1/injected",
        "log/events",
    ]:
        assert entity in data, entity
    # the reference is left out of the RMSE panel
    assert not [e for e in data if e.startswith("metrics/rmse/T1")]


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


def test_bias_is_a_panel_per_channel_in_its_unit_with_the_injected_value(recording):
    path, result, data = recording
    final = result.bias["R1"]

    def last(entity: str) -> float:
        return data[entity]["Scalars:scalars"][-1][1][0]

    value = last("bias/range_m/R1/estimate")
    sigma = (last("bias/range_m/R1/plus_sigma") - last("bias/range_m/R1/minus_sigma")) / 2
    assert 0 < sigma < 100.0
    assert abs(value - final.range_m) <= 3 * sigma
    assert abs(value - 50.0) <= 4 * sigma
    assert {v[0] for _, v in data["bias/range_m/R1/injected"]["Scalars:scalars"]} == {50.0}
    # bearing in mrad: the injected 0.001 rad is 1 mrad, the estimate the state's times 1000
    assert {v[0] for _, v in data["bias/bearing_mrad/R1/injected"]["Scalars:scalars"]} == {1.0}
    bearing = last("bias/bearing_mrad/R1/estimate")
    assert bearing == pytest.approx(final.bearing_rad * 1e3, rel=1e-9, abs=1e-12)
    views = read_views(path)
    assert views["range offset, m"]["origin"] == "bias/range_m"
    assert views["bearing offset, mrad"]["origin"] == "bias/bearing_mrad"
    assert "range gain, ppm" not in views  # the paper's calibrator estimates offsets only
    names = read_static(path)
    assert names["bias/range_m/R1/injected"]["SeriesLines:names"] == ["R1 injected"]
    assert names["bias/bearing_mrad/R1/estimate"]["SeriesLines:names"] == ["R1 estimate"]


def test_events_are_logged(recording):
    _, _, data = recording
    texts = [t for _, batch in data["log/events"]["TextLog:text"] for t in batch]
    assert any(t.startswith("R1: start -> uncorrected") for t in texts)
    assert any("uncorrected -> corrected" in t for t in texts)


def test_rmse_series_are_named_and_coloured_by_estimator_with_the_floor(recording):
    path, _, data = recording
    static = read_static(path)
    names = {e: static[e]["SeriesLines:names"] for e in static if e.startswith("metrics/rmse/")}
    assert names == {
        "metrics/rmse/T2/raw": ["T2 raw"],
        "metrics/rmse/T2/corrected": ["T2 corrected"],
        "metrics/rmse/T2/kf_raw": ["T2 KF raw"],
        "metrics/rmse/T2/kf_corrected": ["T2 KF corrected"],
        "metrics/rmse/T2/floor": ["T2 floor (theory)"],
    }
    colours = {static[e]["SeriesLines:colors"][0] for e in names}
    assert len(colours) == len(names)
    floor = {v[0] for _, v in data["metrics/rmse/T2/floor"]["Scalars:scalars"]}
    assert len(floor) == 1
    assert floor.pop() == pytest.approx(floor_rmse_m(SCENARIO)["T2"], rel=1e-12)


def test_the_map_is_fitted_to_the_scenario_with_sites_labels_and_a_scale(recording):
    path, _, data = recording
    static = read_static(path)
    assert static["world/sites/R1"]["Points2D:positions"] == [[0.0, 0.0]]
    assert static["world/sites/R1"]["Points2D:labels"] == ["R1"]
    # the site at (0, 0); the truth: x from 20 km - 150 m/s * 39 s to 20 km, y 30 and 30.5 km
    x1, y1 = 20_000.0, 30_500.0
    pad = 0.1 * max(x1, y1)
    bounds = read_views(path)["map, m"]["bounds"]
    assert bounds["x_range"] == pytest.approx([-pad, x1 + pad])
    assert bounds["y_range"] == pytest.approx([-(y1 + pad), pad])  # drawn north up
    (a, b), label = (
        static["world/scale"]["LineStrips2D:strips"][0],
        static["world/scale"]["LineStrips2D:labels"],
    )
    length = b[0] - a[0]
    assert label == [f"{length / 1000:g} km"] and length == 5000.0  # 1/2/5 x 10^n <= width / 5
    # each target's label where its truth was last
    for target in ("T1", "T2"):
        at = static[f"world/labels/{target}"]
        assert at["Points2D:labels"] == [target]
        last = data[f"world/truth/{target}"]["Points2D:positions"][-1][1][-1]
        assert at["Points2D:positions"] == [last]
    # north up: `world` is mirrored in y, a 2-D view's y axis pointing down
    assert static["world"]["Transform3D:scale"] == [[1.0, -1.0, 1.0]]


def test_corrected_covariances_are_drawn_as_their_1_sigma_ellipses(recording):
    _, _, data = recording
    messages = feed(SCENARIO, SEED)
    corrected = offline_corrections(SCENARIO, messages).values()
    want = []
    for z, var, _ in corrected:
        r, theta = z
        j = np.array([[np.cos(theta), -r * np.sin(theta)], [np.sin(theta), r * np.cos(theta)]])
        want.append((polar_to_cartesian(r, theta), j @ np.diag(var) @ j.T))
    logged = data["world/corrected/R1/ellipses"]["LineStrips2D:strips"]
    points = data["world/corrected/R1"]["Points2D:positions"]
    assert [t for t, _ in logged] == [t for t, _ in points]  # each batch at its plots' time
    strips = [np.array(s) for _, batch in logged for s in batch]
    assert len(strips) == len(want) == SCENARIO.steps
    for strip in strips:
        middle = (strip.max(axis=0) + strip.min(axis=0)) / 2
        centre, cov = min(want, key=lambda w: float(np.hypot(*(w[0] - middle))))
        d = strip - centre
        form = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
        np.testing.assert_allclose(form, 1.0, rtol=1e-3)  # float32 points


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
        assert viewer._web is not None and viewer._web.process is not None
        web_process = viewer._web.process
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


def test_a_bias_model_s_gain_and_clock_offset_get_panels_beside_their_injected_values(tmp_path):
    """The demo's bias-model scenario: each declared parameter, once observable, in a panel of
    its own (added to the layout as it first arrives), its estimate near what was injected."""
    from errxfer.services.demo import DEMO_BIAS_MODEL, with_demo_bias

    scenario = with_demo_bias(Scenario.model_validate({"calibrator": {"kind": "bias_model"}}))
    path = tmp_path / "model.rrd"
    result = run_demo(scenario, seed=SEED, speed=None, viewer=ViewerSettings(save=path))
    assert result.drained
    data = read(path)
    for channel, key, scale in (
        ("range_gain_ppm", "range_gain", 1e6),
        ("clock_offset_s", "time_offset_s", 1.0),
    ):
        injected = {v[0] for _, v in data[f"bias/{channel}/R1/injected"]["Scalars:scalars"]}
        assert injected == {DEMO_BIAS_MODEL[key] * scale}
        value = data[f"bias/{channel}/R1/estimate"]["Scalars:scalars"][-1][1][0]
        hi = data[f"bias/{channel}/R1/plus_sigma"]["Scalars:scalars"][-1][1][0]
        assert abs(value - DEMO_BIAS_MODEL[key] * scale) <= 4 * (hi - value)
    views = read_views(path)
    assert views["range gain, ppm"]["origin"] == "bias/range_gain_ppm"
    assert views["clock offset, s"]["origin"] == "bias/clock_offset_s"


def test_a_geodetic_scenario_is_drawn_on_a_wgs84_map_too(tmp_path):
    from errxfer.services.sites import geodetic_site

    local = Scenario.model_validate({"steps": 15})
    geodetic = local.model_copy(
        update={"feed": local.feed.model_copy(update={"gps_origin": (48.0, 11.0, 500.0)})}
    )
    path = tmp_path / "geo.rrd"
    assert run_demo(geodetic, seed=SEED, speed=None, viewer=ViewerSettings(save=path)).drained
    fixes = [m for m in feed(geodetic, SEED) if isinstance(m, GpsFix)]
    want = np.array(sorted((m.lat_deg, m.lon_deg) for m in fixes), dtype=float)
    logged = sorted(
        tuple(p) for _, batch in read(path)["geo/gps/T1"]["GeoPoints:positions"] for p in batch
    )
    assert len(logged) == len(want) > 10
    np.testing.assert_allclose(logged, want, rtol=0, atol=1e-9)  # degrees: under 0.1 mm
    site = read_static(path)["geo/sites/R1"]["GeoPoints:positions"]
    np.testing.assert_allclose(site, [geodetic_site(geodetic, geodetic.sensor_specs[0])[:2]])
    assert read_views(path)["map, WGS-84"]["kind"] == "Map"


def test_a_viewer_without_a_scene_fits_its_map_to_the_sites_and_the_first_data(client, tmp_path):
    """`errxfer view` on a live bus knows no scenario: the map is fitted, once, to its sites and
    the first batch it logs; the RMSE shows the targets the correction corrects, not the
    reference."""
    import threading

    from errxfer.services.correction.service import CorrectionService
    from errxfer.services.correction.settings import CorrectionSettings
    from errxfer.services.simulator.service import publish_feed
    from errxfer.services.viewer.service import ViewerService
    from tests.integration.conftest import running

    path = tmp_path / "live.rrd"
    viewer = ViewerService(
        ViewerSettings(save=path, sites={"R1": (0.0, 0.0)}, max_clock_skew_s=None), client
    )
    correction = CorrectionService(CorrectionSettings.from_scenario(SCENARIO), client)
    with running(correction, viewer):
        stop = threading.Event()
        publish_feed(SCENARIO, SEED, client, stop, wait_for=("viewer", "correction"))
        assert viewer.wait_until(lambda: viewer.seen["corrected"] >= SCENARIO.steps, 30.0)
    bounds = read_views(path)["map, m"]["bounds"]
    x0, x1 = bounds["x_range"]
    y0, y1 = bounds["y_range"]
    assert x0 < 0.0 < x1 and -y1 < 0.0 < -y0  # the site inside
    assert x1 > 20_000.0 and -y0 > 30_000.0  # and the first scan's targets
    static = read_static(path)
    assert static["world/sites/R1"]["Points2D:labels"] == ["R1"]
    assert "world/scale" in static
    data = read(path)
    assert {"metrics/rmse/T2/raw", "metrics/rmse/T2/corrected"} <= data.keys()
    assert not [e for e in data if e.startswith("metrics/rmse/T1")]
    assert "metrics/rmse/T2/floor" not in data  # no scenario, no theory
