"""An attacker with a valid feed identity, under the shipped access control: the correction,
the tracker and the viewer run under their own identities (deploy/zenoh/router.json5), R1's and
T1's feeds publish a scenario under theirs, and the same identities put hostile payloads on
their own keys beside it (what the router lets them: `test_security.py` shows it denies the
rest, wildcards included). Each is counted and answered with a Rejection by every service that
reads its key, and every good plot is still corrected, tracked and drawn: none dropped."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa

from errxfer.schemas import Scenario, codec
from errxfer.schemas.columns import ARROW_ENCODING, RadarScanColumns, encode_arrow, of_rows
from errxfer.schemas.messages import (
    CorrectedPlot,
    GpsFix,
    Loss,
    RadarPlot,
    Rejection,
    TrackState,
)
from errxfer.services.bus.node import Node
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from errxfer.services.viewer.service import ViewerService, ViewerSettings
from tests.integration.conftest import TIMEOUT_S, Observer, running
from tests.integration.test_security import KEYS, Feeds, deployed, secured  # noqa: F401

STEPS = 40
SCENARIO = Scenario.model_validate({"steps": STEPS})
JSON = codec.DEFAULT_ENCODING


def _arrow(batch: pa.RecordBatch, compression: str | None = None) -> bytes:
    sink = pa.BufferOutputStream()
    options = pa.ipc.IpcWriteOptions(compression=compression)
    with pa.ipc.new_stream(sink, batch.schema, options=options) as writer:
        writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def hostile(plot: RadarPlot, fix: GpsFix) -> list[tuple[str, str, bytes, str, str]]:
    """(identity, key, payload, encoding, the reason each reader gives), made from a good plot
    and fix of the stream where they go: JSON edge cases, Arrow scans that would decode into
    far more than they are, a plot and a fix an hour ahead, and a Loss and a Rejection forged
    by a feed."""
    good = json.loads(codec.encode(plot))
    scan = of_rows(RadarScanColumns, "R1", plot.scan, [plot.model_copy(update={"plot_id": 99})])
    batch = pa.ipc.open_stream(encode_arrow(scan)).read_next_batch()
    rows = 10_000  # each row's target_id the one value of a dictionary, 1,000 bytes: 10 MB cast
    one = pa.DictionaryArray.from_arrays(pa.array(np.zeros(rows, np.int8)), ["T" * 1000])
    wide = pa.RecordBatch.from_arrays(
        [
            pa.array(np.repeat(batch.column(i).to_numpy(zero_copy_only=False), rows))
            for i in range(batch.num_columns)
        ],
        names=batch.schema.names,
    )
    at = wide.schema.get_field_index("target_id")
    shared = wide.set_column(at, "target_id", one).replace_schema_metadata(batch.schema.metadata)
    loss = Loss(
        service="correction",
        instance="a",
        cause="unrecovered",
        key=KEYS.radar("R1"),
        samples=5,
        t_s=fix.t_s,
    )
    rejection = Rejection(
        service="correction",
        key=KEYS.radar("R1"),
        reason="late",
        detail="",
        payload_prefix="",
        payload_bytes=0,
        t_s=fix.t_s,
    )
    radar, scans, gps = KEYS.radar("R1"), KEYS.radar_scan("R1"), KEYS.gps("T1")
    ahead = plot.model_copy(update={"plot_id": 98, "t_s": plot.t_s + 3600.0})
    return [
        (
            "radar-R1",
            radar,
            json.dumps(good).replace(str(plot.range_m), "NaN").encode(),
            JSON,
            "not_finite",
        ),
        ("radar-R1", radar, b"[" * 30_000 + b"]" * 30_000, JSON, "invalid_json"),
        (
            "radar-R1",
            radar,
            codec.encode(plot).replace(
                b'"scan":' + str(plot.scan).encode(), b'"scan":' + b"9" * 5000
            ),
            JSON,
            "invalid_json",
        ),
        (
            "radar-R1",
            radar,
            json.dumps(good | {"sensor_id": "R\u00e91"}).encode(),
            JSON,
            "bad_identifier",
        ),
        ("radar-R1", radar, b"\xef\xbb\xbf" + codec.encode(plot), JSON, "invalid_json"),
        ("radar-R1", radar, codec.encode(rejection), JSON, "missing_field"),
        ("radar-R1", radar, codec.encode(ahead), JSON, "time_jump"),
        ("radar-R1", scans, _arrow(batch, "lz4"), ARROW_ENCODING, "invalid_arrow"),
        ("radar-R1", scans, _arrow(shared), ARROW_ENCODING, "too_large"),
        ("gps-T1", gps, codec.encode(loss), JSON, "missing_field"),
        (
            "gps-T1",
            gps,
            codec.encode(fix.model_copy(update={"t_s": fix.t_s + 3600.0})),
            JSON,
            "time_jump",
        ),
    ]


def test_a_feeds_hostile_payloads_are_rejected_by_every_reader_and_no_good_plot_is_lost(
    secured,  # noqa: F811
    tmp_path: Path,
) -> None:
    messages = [m for m in feed(SCENARIO, 3) if isinstance(m, RadarPlot | GpsFix)]
    correction = CorrectionService(
        CorrectionSettings.from_scenario(SCENARIO), secured.client("correction-a"), instance="a"
    )
    tracker = TrackerService(TrackerSettings.from_scenario(SCENARIO), secured.client("tracker"))
    viewer = ViewerService(
        ViewerSettings(save=tmp_path / "view.rrd", max_clock_skew_s=None), secured.client("viewer")
    )
    at = len(messages) // 3
    plot = next(m for m in messages[at:] if isinstance(m, RadarPlot))
    fix = next(m for m in messages[at:] if isinstance(m, GpsFix) and m.target_id == "T1")
    bad = hostile(plot, fix)
    with (
        Feeds(secured, messages) as feeds,
        Node(secured.client("remote"), "observer") as watcher,
        running(correction, tracker, viewer),
    ):
        tracks_of = f"{KEYS.root}/tracks/"
        watch = Observer(watcher, KEYS.corrected("**"), tracks_of + "**", KEYS.rejected("**"))
        assert feeds.nodes["radar-R1"].wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
        for i, m in enumerate(messages):
            if i == at:
                for identity, key, payload, encoding, _ in bad:
                    feeds.nodes[identity].publish_raw(key, payload, encoding)
            feeds.publish(m)
        radar_bad = [b for b in bad if b[0] == "radar-R1"]
        readers = {"correction": bad, "tracker": radar_bad, "viewer": bad}

        def rejections(s: list) -> Counter[str]:
            return Counter(
                codec.decode(Rejection, r.payload).service for r in s if "/rejected/" in r.key
            )

        def done(s: list) -> bool:
            corrected = [r for r in s if "/corrected/" in r.key]
            seen = rejections(s)
            return len(corrected) >= STEPS and all(seen[k] >= len(v) for k, v in readers.items())

        assert watch.wait_for(done), (len(watch.on(KEYS.corrected(""))), rejections(watch.samples))
        raw_t2 = f"{tracks_of}R1/raw/T2"
        good_t = {m.t_s for m in messages if isinstance(m, RadarPlot) and m.target_id == "T2"}
        assert watch.wait_for(lambda s: sum(r.key == raw_t2 for r in s) >= len(good_t))
        plots = sum(isinstance(m, RadarPlot) for m in messages)
        assert viewer.wait_until(lambda: viewer.seen["radar"] >= plots, TIMEOUT_S)
        got = watch.messages(KEYS.rejected(""), KEYS)
        corrected = [
            m for m in watch.messages(KEYS.corrected(""), KEYS) if isinstance(m, CorrectedPlot)
        ]
        tracks = [
            m
            for m in watch.messages(tracks_of, KEYS)
            if isinstance(m, TrackState) and m.source == "raw"
        ]
    for service, expected in readers.items():
        reasons = Counter(r.reason for r in got if r.service == service)
        assert reasons == Counter(b[4] for b in expected), service
    assert sorted(p.scan for p in corrected) == list(range(STEPS))  # every good plot, once
    assert {s.t_s for s in tracks if s.target_id == "T2"} == good_t  # none at the forged time
    assert viewer.seen["radar"] == plots  # each good one drawn, none of the hostile
