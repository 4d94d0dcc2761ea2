"""Every encoding of the radar's plots over real zenoh: the same corrections as the offline core."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from errxfer.schemas import BiasState, Scenario, codec, columns
from errxfer.schemas.columns import ARROW_ENCODING, RadarScanColumns, of_rows
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import (
    CorrectedPlot,
    CorrectedScan,
    GpsFix,
    Quality,
    RadarPlot,
    RadarScan,
)
from errxfer.services.bus.node import Node
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.integration.conftest import TIMEOUT_S, running
from tests.integration.test_pipeline import SCENARIO, corrected_count
from tests.integration.test_prometheus import scrape
from tests.offline import offline_corrections
from tests.unit.test_correction_engine import MULTI

KEYS = Keys()
FORMS = {  # how the feed sends its plots -> the encoding its corrections come back in
    "plot": codec.encoding(CorrectedPlot),
    "rows": codec.encoding(CorrectedScan),
    "json": "application/json;CorrectedScanColumns",
    "arrow": ARROW_ENCODING,
}


def _messages(form: str, seed: int, scenario: Scenario = SCENARIO) -> list[tuple[str, bytes, str]]:
    """The feed's GPS fixes and plots (a scan per message unless `plot`), as (key, payload,
    encoding), each scan sent once its last plot is in."""
    out: list[tuple[str, bytes, str]] = []
    scan: list[RadarPlot] = []

    def flush() -> None:
        if not scan:
            return
        sensor, k = scan[0].sensor_id, scan[0].scan
        key = KEYS.radar_scan(sensor)
        if form == "rows":
            rows = RadarScan(sensor_id=sensor, scan=k, plots=scan)
            out.append((key, codec.encode(rows), codec.encoding(RadarScan)))
        else:
            batch = of_rows(RadarScanColumns, sensor, k, scan)
            out.append((key, *columns.encode(batch, arrow=form == "arrow")))
        scan.clear()

    for m in feed(scenario, seed):
        if isinstance(m, GpsFix):
            out.append((KEYS.gps(m.target_id), codec.encode(m), codec.encoding(GpsFix)))
        elif isinstance(m, RadarPlot) and form == "plot":
            out.append((KEYS.radar(m.sensor_id), codec.encode(m), codec.encoding(RadarPlot)))
        elif isinstance(m, RadarPlot):
            if scan and (m.sensor_id, m.scan) != (scan[0].sensor_id, scan[0].scan):
                flush()
            scan.append(m)
    flush()
    return out


def _corrected(samples) -> list[Any]:
    out = []
    for s in samples:
        message = columns.decode_sample(KEYS.schema(s.key), s.payload, s.encoding)  # type: ignore[arg-type]
        if isinstance(message, columns.Columns):
            out += message.messages()
        elif isinstance(message, CorrectedScan):
            out += message.plots
        else:
            out.append(message)
    return out


@pytest.mark.parametrize("form", FORMS)
def test_every_encoding_gives_the_offline_cores_corrections_in_its_own_encoding(
    client, observe, form
):
    seed = 3
    watch = observe(KEYS.corrected("**"), KEYS.corrected_scan("**"))
    settings = CorrectionSettings.from_scenario(SCENARIO, max_clock_skew_s=None)
    n = corrected_count(SCENARIO)
    with running(CorrectionService(settings, client)), Node(client, "feeder") as feeder:
        for key in (KEYS.radar("R1"), KEYS.radar_scan("R1")):
            assert feeder.wait_subscribed(key, TIMEOUT_S)
        for key, payload, encoding in _messages(form, seed):
            feeder.publish_raw(key, payload, encoding)
        assert watch.wait_for(lambda s: len(_corrected(s)) >= n), f"{len(watch.samples)} of {n}"
    assert {s.encoding for s in watch.samples} == {FORMS[form]}
    got = _corrected(watch.samples)
    want = offline_corrections(SCENARIO, feed(SCENARIO, seed))
    assert sorted((p.scan, p.plot_id) for p in got) == sorted((k[1], k[2]) for k in want)  # once
    for plot in got:
        z, var, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
        np.testing.assert_allclose([plot.covariance[0][0], plot.covariance[1][1]], var, rtol=1e-9)


@pytest.mark.parametrize("arrow", [True, False], ids=["arrow", "json"])
def test_a_scans_bad_rows_are_rejected_each_and_its_good_rows_corrected(client, observe, arrow):
    seed = 3
    watch = observe(KEYS.corrected_scan("**"), KEYS.rejected("**"))
    settings = CorrectionSettings.from_scenario(SCENARIO, max_clock_skew_s=None)
    messages = _messages("arrow" if arrow else "json", seed)
    bad = {}  # scan -> (plot_id, reason)
    for i, (key, payload, encoding) in enumerate(messages):
        if key != KEYS.radar_scan("R1"):
            continue
        batch = columns.decode_sample(RadarScan, payload, encoding)
        assert isinstance(batch, columns.Columns)
        if batch.scan % 4 == 1:  # a non-reference plot of every fourth scan goes bad
            data = dict(batch.data)
            row = int(np.flatnonzero(data["target_id"] != "T1")[0])
            name, value, reason = (
                ("range_m", -1.0, "out_of_range")
                if batch.scan % 8 == 1
                else ("t_s", np.inf, "not_finite")
            )
            data[name] = data[name].copy()
            data[name][row] = value
            bad[batch.scan] = (int(data["plot_id"][row]), reason)
            batch = columns.Columns(RadarScanColumns, batch.sensor_id, batch.scan, data)
            messages[i] = (key, *columns.encode(batch, arrow))
    n = corrected_count(SCENARIO) - len(bad)
    with running(CorrectionService(settings, client)), Node(client, "feeder") as feeder:
        assert feeder.wait_subscribed(KEYS.radar_scan("R1"), TIMEOUT_S)
        for key, payload, encoding in messages:
            feeder.publish_raw(key, payload, encoding)

        def done(samples) -> bool:
            scans = [s for s in samples if s.key.startswith(KEYS.corrected_scan(""))]
            rejected = [s for s in samples if s.key.startswith(KEYS.rejected(""))]
            return len(_corrected(scans)) >= n and len(rejected) >= len(bad)

        assert watch.wait_for(done)
    got = _corrected(watch.on(KEYS.corrected_scan("")))
    want = offline_corrections(SCENARIO, feed(SCENARIO, seed))
    assert sorted((p.scan, p.plot_id) for p in got) == sorted(
        (k[1], k[2]) for k in want if bad.get(k[1], (None,))[0] != k[2]
    )
    rejections = watch.messages(KEYS.rejected(""), KEYS)
    assert sorted((r.reason, r.detail.split(":")[0]) for r in rejections) == sorted(
        (reason, f"plot {plot_id}") for plot_id, reason in bad.values()
    )
    assert {r.key for r in rejections} == {KEYS.radar_scan("R1")}


def test_four_references_in_arrow_scans_with_their_quality_and_latency(client, observe):
    """Where scans as columns meet several references: MULTI's plots as Arrow scans through a
    real correction service with its metrics on. Every plot, each reference's own corrected from
    the three others, is the offline core's to 1e-9, once, back in Arrow; the leave-one-out
    Quality of the four comes on quality/R1 and is the state's; a latency for each plot out."""
    seed = 7
    watch = observe(KEYS.corrected_scan("**"), KEYS.quality("**"))
    settings = CorrectionSettings.from_scenario(
        MULTI, max_clock_skew_s=None, quality_interval_s=0.0
    )
    correction = CorrectionService(settings, client.model_copy(update={"metrics_port": 0}))
    want = offline_corrections(MULTI, feed(MULTI, seed))
    last_t_s = float(MULTI.steps - 1)

    def done(samples) -> bool:
        scans = [s for s in samples if s.key.startswith(KEYS.corrected_scan(""))]
        qualities = watch.messages(KEYS.quality(""), KEYS)
        return len(_corrected(scans)) >= len(want) and any(q.t_s >= last_t_s for q in qualities)

    with running(correction), Node(client, "feeder") as feeder:
        assert feeder.wait_subscribed(KEYS.radar_scan("R1"), TIMEOUT_S)
        for key, payload, encoding in _messages("arrow", seed, MULTI):
            feeder.publish_raw(key, payload, encoding)
        assert watch.wait_for(done)
        url = correction.node.metrics_url
        assert url is not None
        page = scrape(url)
        state = codec.decode(BiasState, feeder.query_now(KEYS.state("R1"))[0][1])
    scans = watch.on(KEYS.corrected_scan(""))
    assert {s.encoding for s in scans} == {ARROW_ENCODING}
    got = _corrected(scans)
    assert sorted((p.scan, p.plot_id) for p in got) == sorted((k[1], k[2]) for k in want)
    for plot in got:
        z, var, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
        np.testing.assert_allclose([plot.covariance[0][0], plot.covariance[1][1]], var, rtol=1e-9)
    own = [p for p in got if p.target_id is not None and p.target_id in "ABCD"]
    assert len(own) == 4 * MULTI.steps  # scan 0's (no GPS yet) out uncorrected, as targets'
    assert all(p.reference_target_id not in (None, p.target_id) for p in own if p.scan > 0)
    assert {p.status for p in own if p.scan == 0} == {"uncorrected"}
    quality = watch.messages(KEYS.quality(""), KEYS)[-1]
    assert isinstance(quality, Quality) and quality.references == ["A", "B", "C", "D"]
    assert quality == state.quality and quality.samples > 0
    assert page[("errxfer_latency_seconds_count", frozenset())] == len(got)


def test_the_readme_arrow_subscriber_decodes_a_running_pipelines_scans(client, router):
    """deploy/examples/subscribe_scans.py (shown in the README), in its own process."""
    example = Path(__file__).resolve().parents[2] / "deploy" / "examples" / "subscribe_scans.py"
    proc = subprocess.Popen(
        [sys.executable, str(example), router], stdout=subprocess.PIPE, text=True
    )
    stdout = proc.stdout
    assert stdout is not None
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(stdout.readline() for _ in range(5)))
    settings = CorrectionSettings.from_scenario(SCENARIO, max_clock_skew_s=None)
    try:
        with running(CorrectionService(settings, client)), Node(client, "feeder") as feeder:
            reader.start()
            assert feeder.wait_subscribed(KEYS.corrected_scan("R1"), TIMEOUT_S)  # the example's
            assert feeder.wait_subscribed(KEYS.radar_scan("R1"), TIMEOUT_S)
            for key, payload, encoding in _messages("arrow", 1):
                feeder.publish_raw(key, payload, encoding)
            reader.join(TIMEOUT_S)
            assert not reader.is_alive(), f"the example printed {len(lines)} lines"
    finally:
        proc.kill()
        proc.wait(10)
    for line in lines:
        sensor, _, n, status, mean_range = line.split()
        assert (sensor, n) == ("R1", "2")
        assert status in {"corrected", "uncorrected"}
        assert 30_000 < float(mean_range) < 40_000
