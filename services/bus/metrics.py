"""A service instance's Prometheus metrics: a registry of its own (two services in one process,
or two tests, never share one), read at each scrape from the counters the node and the service
already keep (nothing is counted twice), served on /metrics only when a port is set.

What `errxfer state` holds, as metric families:

| family | labels | from |
|---|---|---|
| `errxfer_received_total` | | samples the service took from its inbox, good or bad |
| `errxfer_published_total` | `kind` | messages published, by key kind (`corrected`, ...) |
| `errxfer_rejected_total` | `reason` | Rejections, by their reason (`schema`, `clock_skew`, ...) |
| `errxfer_lost_total` | `cause` | samples announced lost (`unrecovered`, `shed`, `scans_skipped`) |
| `errxfer_events_total` | `event` | the node's other counters (`internal_error`, `recorded`, ...) |
| `errxfer_inbox_depth` | | samples waiting in the inbox now |
| `errxfer_plots_in_total` | `sensor` | plots a sensor's engine filed |
| `errxfer_plots_out_total` | `sensor`, `status` | plots sent out, by `PlotStatus` |
| `errxfer_sensor_events_total` | `sensor`, `event` | a sensor's other counters (`references`) |
| `errxfer_calibration_samples` | `sensor` | reference samples in the sensor's calibration |
| `errxfer_latency_seconds` | | histogram, receive to publish of each corrected plot |

A page is made again only once the last one (of its format) is older than `PAGE_REUSE` times
what making it took, as the correction's `state/` answers are: a flood of scrapes (any reader
of the port may ask) makes pages a tenth of the time at most, however many sensors it names,
and holds the correction's lock (a 10,000-sensor page reads every sensor's state under it) as
little. Before, each scrape made the page afresh: 0.6 s of CPU for 10,000 sensors, 0.23 s of
it under the lock, and a few readers asking at once held the loop up all the time.
"""

from __future__ import annotations

import gzip
import threading
from bisect import bisect_left
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, get_args

import numpy as np
from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import (
    choose_encoder,
    gzip_accepted,
    make_wsgi_app,
    start_http_server,
)
from prometheus_client.registry import Collector

from errxfer.schemas.messages import PlotStatus
from errxfer.services.bus import clock

STATUSES = frozenset(get_args(PlotStatus))
# The node's counters that are sums of a labelled family (`rejected`), or counted there again
# once announced (`shed`, `missed`: `lost_total{cause="shed"|"unrecovered"}`).
TOTALS = frozenset({"received", "rejected", "shed", "missed"})
#: The node's counters `{prefix}{label value}`, each a labelled family: name, label, help.
LABELLED = (
    ("published.", "published", "kind", "messages published, by key kind"),
    ("rejected.", "rejected", "reason", "samples rejected, by reason"),
    ("announced.", "lost", "cause", "samples announced lost, by cause"),
)
#: Latency buckets, s: a plot goes out in milliseconds, or waits for its reference: up to
#: `max_wait_s` (1 s) on a radar whose scan comes at once, up to a scan period more (10-12 s on a
#: long-range radar) on one whose plots come as it turns.
LATENCY_BUCKETS_S = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    20.0,
    30.0,
)
PAGE_REUSE = 9.0  # a page is reused for this many times what making it took
FEW_LATENCIES = 16  # fewer latencies than this are bucketed in Python (numpy's cost per call)


class MetricsUnavailable(OSError):
    """The metrics endpoint cannot listen where it was told to (a busy port, an unknown host):
    refused at start-up."""


@dataclass(frozen=True, slots=True)
class SensorReading:
    """One sensor's counters (`plots`, each status, the others) and its calibration's samples."""

    counters: Mapping[str, int]
    calibration_samples: int


def _prefixed(counters: Mapping[str, int], prefix: str) -> Iterator[tuple[str, int]]:
    for key, n in counters.items():
        if key.startswith(prefix):
            yield key[len(prefix) :], n


class _Reader(Collector):
    """The collector: reads the live counters at each scrape."""

    def __init__(
        self,
        counters: Callable[[], Mapping[str, int]],
        depth: Callable[[], int],
        sensors: Callable[[], Mapping[str, SensorReading]],
    ) -> None:
        self.counters, self.depth, self.sensors = counters, depth, sensors

    def collect(self) -> Iterator[Metric]:
        counters = self.counters()
        yield CounterMetricFamily(
            "errxfer_received", "samples taken from the inbox", value=counters.get("received", 0)
        )
        for prefix, name, label, text in LABELLED:
            family = CounterMetricFamily(f"errxfer_{name}", text, labels=[label])
            for value, n in sorted(_prefixed(counters, prefix)):
                family.add_metric([value], n)
            yield family
        events = CounterMetricFamily(
            "errxfer_events", "the node's other counters", labels=["event"]
        )
        for key, n in sorted(counters.items()):
            if key not in TOTALS and not key.startswith(tuple(p for p, *_ in LABELLED)):
                events.add_metric([key], n)
        yield events
        yield GaugeMetricFamily("errxfer_inbox_depth", "samples in the inbox", value=self.depth())
        yield from self._sensor_families(self.sensors())

    @staticmethod
    def _sensor_families(sensors: Mapping[str, SensorReading]) -> Iterator[Metric]:
        plots_in = CounterMetricFamily(
            "errxfer_plots_in", "plots filed, per sensor", labels=["sensor"]
        )
        plots_out = CounterMetricFamily(
            "errxfer_plots_out",
            "plots sent out, per sensor and status",
            labels=["sensor", "status"],
        )
        other = CounterMetricFamily(
            "errxfer_sensor_events", "a sensor's other counters", labels=["sensor", "event"]
        )
        samples = GaugeMetricFamily(
            "errxfer_calibration_samples", "samples in the calibration", labels=["sensor"]
        )
        for sensor, reading in sorted(sensors.items()):
            for key, n in sorted(reading.counters.items()):
                if key == "plots":
                    plots_in.add_metric([sensor], n)
                elif key in STATUSES:
                    plots_out.add_metric([sensor, key], n)
                else:
                    other.add_metric([sensor, key], n)
            samples.add_metric([sensor], reading.calibration_samples)
        yield from (plots_in, plots_out, other, samples)


@dataclass(frozen=True, slots=True)
class _Page:
    made_s: float  # when (the service's clock)
    good_for_s: float
    body: bytes
    gzipped: list[bytes]  # its gzip, once asked for


class _Pages:
    """The endpoint's WSGI app: a GET answered with the whole page, in the format the scraper
    accepts (text or OpenMetrics, gzip or not), made again only once the last one of that
    format is older than `PAGE_REUSE` times what making it took; one made at a time (a
    scraper that comes meanwhile waits for it, without CPU). A `name[]` filter is not honoured
    (every filter would be a page of its own, made afresh): Prometheus asks for none. OPTIONS,
    other methods and /favicon.ico are prometheus_client's answers."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.other = make_wsgi_app(registry)
        self._lock = threading.Lock()
        self._pages: dict[str, _Page] = {}  # by content type

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]) -> list[bytes]:
        if environ["REQUEST_METHOD"] != "GET" or environ.get("PATH_INFO") == "/favicon.ico":
            result: list[bytes] = self.other(environ, start_response)
            return result
        encoder, content_type = choose_encoder(environ.get("HTTP_ACCEPT", ""))
        zipped = gzip_accepted(environ.get("HTTP_ACCEPT_ENCODING", ""))
        page = self.page(encoder, content_type)
        headers = [("Content-Type", content_type)]
        if zipped:
            headers.append(("Content-Encoding", "gzip"))
        start_response("200 OK", headers)
        with self._lock:
            if zipped and not page.gzipped:
                page.gzipped.append(gzip.compress(page.body))
        return [page.gzipped[0] if zipped else page.body]

    def page(self, encoder: Callable[[CollectorRegistry], bytes], content_type: str) -> _Page:
        with self._lock:
            start = clock.now()
            page = self._pages.get(content_type)
            if page is None or start - page.made_s >= page.good_for_s:
                body = encoder(self.registry)
                page = _Page(start, PAGE_REUSE * (clock.now() - start), body, [])
                self._pages[content_type] = page
            return page


class Metrics:
    """A registry per service instance, its latency histogram, and (`serve`) its endpoint."""

    def __init__(
        self,
        counters: Callable[[], Mapping[str, int]],
        depth: Callable[[], int],
        sensors: Callable[[], Mapping[str, SensorReading]] = dict,
    ) -> None:
        self.registry = CollectorRegistry()
        self.registry.register(_Reader(counters, depth, sensors))
        self.latency = Histogram(
            "errxfer_latency_seconds",
            "receive to publish of each corrected plot, s",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.pages = _Pages(self.registry)
        self._bounds = np.array([*LATENCY_BUCKETS_S, np.inf])
        self._bound_list = self._bounds.tolist()
        self._server: Any = None
        self._thread: threading.Thread | None = None

    def observe_latency(self, seconds: list[float]) -> None:
        """Observe each latency (s), as `latency.observe` of each in turn would: each counted in
        the first bucket whose bound is at least it (+Inf for NaN), the sum of them added; one
        increment per bucket instead of per plot. A few found by bisection, without numpy's
        cost per call; many by one search."""
        hist: Any = self.latency  # its per-bucket counts (not cumulative) and sum
        last = len(self._bounds) - 1  # NaN sorts past +Inf
        found: dict[int, int] = {}  # bucket -> how many
        if len(seconds) < FEW_LATENCIES:
            bounds = self._bound_list
            for x in seconds:
                i = last if x != x else bisect_left(bounds, x)
                found[i] = found.get(i, 0) + 1
            total = sum(seconds)
        else:
            values = np.array(seconds)
            counts = np.bincount(np.minimum(np.searchsorted(self._bounds, values), last))
            seen = np.flatnonzero(counts)
            found = dict(zip(seen.tolist(), counts[seen].tolist(), strict=True))
            total = float(np.sum(values))
        for i, n in found.items():
            hist._buckets[i].inc(n)
        hist._sum.inc(total)

    def serve(self, host: str, port: int) -> str:
        """Serve /metrics on host:port (0: a free port); returns its URL. MetricsUnavailable, one
        line, when it cannot listen there."""
        try:
            self._server, self._thread = start_http_server(port, host, self.registry)
        except OSError as exc:
            raise MetricsUnavailable(
                f"cannot serve metrics on {host}:{port} (--metrics-host, --metrics-port;"
                f" ERRXFER_METRICS_HOST, ERRXFER_METRICS_PORT): {exc.strerror or exc}"
            ) from None
        self._server.set_app(self.pages)  # (a scrape before this one is prometheus_client's)
        return f"http://{host}:{self._server.server_port}/metrics"

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
