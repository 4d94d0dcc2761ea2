"""Each service's /metrics over HTTP on 127.0.0.1: a real correction on a real router, a known
number of good plots and bad messages, the parsed counters equal to what an independent observer
on the bus saw."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import urllib.request
from collections import Counter

import pytest
from prometheus_client.parser import text_string_to_metric_families

from errxfer.schemas import BiasState, GpsFix, RadarPlot, Scenario, codec
from errxfer.schemas.keys import Keys
from errxfer.services.bus.metrics import MetricsUnavailable
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.demo import free_endpoint
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import key_of
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from tests.integration.conftest import TIMEOUT_S, running

KEYS = Keys()
SCENARIO = Scenario.model_validate(
    {
        "steps": 15,
        "bias": {"range_m": 60.0, "bearing_rad": 0.0015},
        "correlation": {"rho": 0.9},
        "targets": [
            {"id": "T1", "reference": True, "start_m": [20000, 30000], "velocity_mps": [-150, 0]},
            {"id": "T2", "start_m": [20000, 30500], "velocity_mps": [-150, 0]},
            {"id": "T3", "start_m": [19000, 31000], "velocity_mps": [-120, 30]},
        ],
    }
)


def scrape(url: str) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    """Every sample of the page: (name, labels) -> value."""
    with urllib.request.urlopen(url, timeout=5) as response:
        assert response.status == 200
        text = response.read().decode()
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def labelled(page: dict, name: str, label: str) -> dict[str, float]:
    """{label value: value} of one labelled sample name."""
    return {dict(k)[label]: v for (n, k), v in page.items() if n == name and label in dict(k)}


def test_metrics_count_what_the_correction_received_published_rejected_and_lost(client, observe):
    watch = observe(KEYS.corrected("**"), KEYS.rejected("**"), KEYS.missed("**"))
    bus = client.model_copy(update={"metrics_port": 0})
    correction = CorrectionService(CorrectionSettings.from_scenario(SCENARIO), bus, "m1")
    lost = {5, 6, 7}  # the radar's scans that never arrive: a loss
    messages = [
        m
        for m in feed(SCENARIO, 5)
        if isinstance(m, GpsFix) or (isinstance(m, RadarPlot) and m.scan not in lost)
    ]
    plots = sum(isinstance(m, RadarPlot) for m in messages)
    plot = next(m for m in messages if isinstance(m, RadarPlot))
    bad = {  # key, payload -> the reason it is refused for
        (KEYS.radar("R1"), b"{not json"): "invalid_json",
        (KEYS.radar("R1"), b"[1, 2"): "invalid_json",
        (KEYS.gps("T1"), b"{oops"): "invalid_json",
        (KEYS.radar("R1"), b'{"schema_version": 1}'): "missing_field",
        (KEYS.radar("R1"), json.dumps({**plot.model_dump(), "range_m": -5}).encode()): (
            "out_of_range"
        ),
    }
    with running(correction), Node(client, "feeder") as feeder:
        url = correction.node.metrics_url
        assert url is not None and url.startswith("http://127.0.0.1:")
        half = len(messages) // 2
        for m in messages[:half]:
            feeder.publish(key_of(KEYS, m), m)
        for key, payload in bad:
            feeder.session.put(key, payload)
        for m in messages[half:]:
            feeder.publish(key_of(KEYS, m), m)
        total = len(messages) + len(bad)
        assert correction.wait_until(
            lambda: correction.counters["received"] >= total and correction.engine.idle(), TIMEOUT_S
        )
        corrected = correction.counters["published.corrected"]
        assert watch.wait_for(lambda s: sum("/corrected/" in x.key for x in s) >= corrected)
        assert watch.wait_for(lambda s: sum("/rejected/" in x.key for x in s) >= len(bad))
        assert watch.wait_for(lambda s: any("/missed/" in x.key for x in s))
        state = codec.decode(BiasState, feeder.query_now(KEYS.state("R1"))[0][1])
        page = scrape(url)

    seen = watch.messages(KEYS.corrected(""), KEYS)
    assert page[("errxfer_received_total", frozenset())] == total
    assert labelled(page, "errxfer_rejected_total", "reason") == Counter(bad.values())
    assert labelled(page, "errxfer_published_total", "kind")["corrected"] == len(seen)
    assert labelled(page, "errxfer_published_total", "kind")["rejected"] == len(bad)
    assert page[("errxfer_plots_in_total", frozenset({("sensor", "R1")}))] == plots
    out = {dict(k)["status"]: v for (n, k), v in page.items() if n == "errxfer_plots_out_total"}
    assert out == Counter(p.status for p in seen)
    assert page[("errxfer_calibration_samples", frozenset({("sensor", "R1")}))] == state.samples
    assert state.samples > 0
    assert page[("errxfer_inbox_depth", frozenset())] == 0
    losses = [m for m in watch.messages(KEYS.missed(""), KEYS) if m.cause == "scans_skipped"]
    assert sum(m.samples for m in losses) == len(lost)
    assert labelled(page, "errxfer_lost_total", "cause") == {"scans_skipped": len(lost)}
    skipped = frozenset({("sensor", "R1"), ("event", "scans_skipped")})
    assert page[("errxfer_sensor_events_total", skipped)] == len(lost)
    # one latency per corrected plot, each between its receipt and the scrape
    assert page[("errxfer_latency_seconds_count", frozenset())] == len(seen)
    assert 0 < page[("errxfer_latency_seconds_sum", frozenset())] < len(seen) * TIMEOUT_S
    assert page[("errxfer_latency_seconds_bucket", frozenset({("le", "+Inf")}))] == len(seen)


def test_each_service_in_a_process_has_its_own_registry(client):
    bus = client.model_copy(update={"metrics_port": 0})
    correction = CorrectionService(CorrectionSettings.from_scenario(SCENARIO), bus, "m2")
    tracker = TrackerService(TrackerSettings.from_scenario(SCENARIO), bus, "m2")
    with running(correction, tracker), Node(client, "feeder") as feeder:
        feeder.session.put(KEYS.radar("R1"), b"{not json")  # both read radar/
        for _ in range(2):
            feeder.session.put(KEYS.corrected("R1"), b"{not json")  # the tracker only
        assert correction.wait_until(lambda: correction.counters["received"] == 1, TIMEOUT_S)
        assert tracker.wait_until(lambda: tracker.counters["received"] == 3, TIMEOUT_S)
        assert correction.node.metrics_url != tracker.node.metrics_url
        mine = scrape(correction.node.metrics_url or "")
        theirs = scrape(tracker.node.metrics_url or "")
    assert labelled(mine, "errxfer_rejected_total", "reason") == {"invalid_json": 1}
    assert labelled(theirs, "errxfer_rejected_total", "reason") == {"invalid_json": 3}
    assert mine[("errxfer_received_total", frozenset())] == 1
    assert theirs[("errxfer_received_total", frozenset())] == 3


def test_metrics_are_off_by_default(client):
    correction = CorrectionService(CorrectionSettings.from_scenario(SCENARIO), client, "m3")
    with running(correction):
        assert correction.node.metrics_url is None


def test_a_busy_metrics_port_is_one_line_and_exit_status_2(router):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        busy = f"cannot serve metrics on 127.0.0.1:{port} "
        bus = BusSettings(connect=[router], metrics_port=port)
        with pytest.raises(MetricsUnavailable, match=busy), Node(bus, "x", serve_metrics=True):
            pass
        done = subprocess.run(
            [sys.executable, "-m", "errxfer", "correct", "--connect", router],
            capture_output=True,
            text=True,
            timeout=60,
            env={"ERRXFER_METRICS_PORT": str(port), "PATH": ""},
        )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"errxfer: {busy}") and lines[0].endswith("Address already in use")


def test_a_health_check_never_binds_the_services_metrics_port(router):
    """`errxfer alive` shares the service's environment (compose) but serves no metrics: with
    the port taken, it still answers."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        done = subprocess.run(
            [sys.executable, "-m", "errxfer", "alive", "router", "--connect", router],
            capture_output=True,
            text=True,
            timeout=60,
            env={"ERRXFER_METRICS_PORT": str(held.getsockname()[1]), "PATH": ""},
        )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "errxfer/alive/router/test"


def test_a_feed_counts_what_it_published_by_kind(client):
    """The simulator's and replay's nodes serve the same families (what they published)."""
    messages = feed(SCENARIO, 6)
    bus = client.model_copy(update={"metrics_port": 0})
    with Node(bus, "simulator", serve_metrics=True) as node:
        for m in messages:
            node.publish(key_of(KEYS, m), m)
        page = scrape(node.metrics_url or "")
    kinds = Counter(KEYS.parse(key_of(KEYS, m)).kind for m in messages)  # type: ignore[union-attr]
    assert labelled(page, "errxfer_published_total", "kind") == kinds
    assert set(kinds) == {"radar", "gps", "truth"}


def test_an_unknown_metrics_host_is_refused_before_the_bus_is_joined():
    host = "no-such-host.invalid"  # and no router: joining would wait
    bus = BusSettings(connect=[free_endpoint()], metrics_port=0, metrics_host=host)
    refused = rf"^cannot serve metrics on {re.escape(host)}:0 "
    with pytest.raises(MetricsUnavailable, match=refused), Node(bus, "x", serve_metrics=True):
        pass
