"""A flood from one allowed identity costs only its own feed: real zenoh, a real correction."""

from __future__ import annotations

import logging
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys, Parsed
from errxfer.schemas.messages import CorrectedPlot, GpsFix, Loss, Message, RadarPlot, Rejection
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import (
    LOG_BURST,
    LOG_INTERVAL_S,
    REJECTION_BURST,
    REJECTION_INTERVAL_S,
    Node,
)
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.geometry import cartesian_to_polar, wrap_angle
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from tests.integration.conftest import TIMEOUT_S, Observer, running

KEYS = Keys()
PER_SCAN = 4  # T1 (the reference) and three others
CORRECTED = PER_SCAN - 1  # per scan: the reference's own plot is not corrected
RATE_SCANS = 20.0
FLOOD_S = 3.0
FLOOD_RATE = 20_000.0  # samples/s: more than the correction refused before, 20 MB/s

FLOODER = """
import sys, time, zenoh, json
endpoint, key = sys.argv[1], sys.argv[2]
seconds, rate, dup = float(sys.argv[3]), float(sys.argv[4]), sys.argv[5].encode()
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
junk = [b"{" + bytes([48 + i % 10]) * 1023 for i in range(10)]  # 1 KB that is not JSON
with zenoh.open(conf) as session:
    pub = session.declare_publisher(key)
    n, t0 = 0, time.monotonic()
    while time.monotonic() < t0 + seconds:
        for payload in junk:
            pub.put(payload)
        pub.put(dup)  # valid, but a repeat: refused as a duplicate
        n += 11
        time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
    pub.undeclare()
print(n)
"""


T0_S = time.time()


def east_m(t_s: float) -> float:
    """T1 back and forth at 150 m/s: a plausible track whenever the test runs (a pass that
    jumped back every 100 s of the clock was, rightly, taken for a relocation)."""
    k = (t_s - T0_S) % 400.0
    return 20_000.0 - 150.0 * (k if k < 200.0 else 400.0 - k)


def plot(sensor: str, scan: int, i: int, t_s: float) -> RadarPlot:
    rng = np.random.default_rng([scan, i, sensor == "R2"])
    x = np.array([east_m(t_s), 30_000.0 + 400.0 * i])
    r, b = cartesian_to_polar(x) + rng.normal(0, [50.0, 0.0005])
    return RadarPlot(
        sensor_id=sensor,
        scan=scan,
        plot_id=i,
        t_s=t_s,
        target_id=f"T{i + 1}",
        range_m=float(r),
        bearing_rad=float(wrap_angle(b)),
        sigma_range_m=50.0,
        sigma_bearing_rad=0.0005,
    )


def fix(t_s: float) -> GpsFix:
    return GpsFix(target_id="T1", t_s=t_s, x_m=east_m(t_s), y_m=30_000.0, sigma_m=1.0)


def stream(node: Node, sent: dict[tuple[int, int], float], first: int, scans: int) -> None:
    """R1 and R2 (and T1's GPS) at RATE_SCANS scans/s, stamped at the wall clock; the time each
    of R2's plots was sent goes in `sent`."""
    t0 = time.monotonic()
    for k in range(first, first + scans):
        t_s = time.time()
        node.publish(KEYS.gps("T1"), fix(t_s))
        for i in range(PER_SCAN):
            node.publish(KEYS.radar("R1"), plot("R1", k, i, t_s))
            sent[(k, i)] = time.time()
            node.publish(KEYS.radar("R2"), plot("R2", k, i, t_s))
        time.sleep(max(0.0, t0 + (k - first + 1) / RATE_SCANS - time.monotonic()))


def payloads(watch: Observer, key_prefix: str) -> list[bytes]:
    """Each message once: the node under the watch drops a publisher's repeat (its sample from
    the cache and live) by its sequence number. Two messages may be equal byte for byte (two
    refusals of the same junk received in one drain: the same text, the same time)."""
    return [s.payload for s in watch.on(key_prefix)]


def latencies(
    watch: Observer, sent: dict[tuple[int, int], float], scans: range
) -> dict[tuple[int, int], tuple[str, float]]:
    """(status, latency in s) of each of R2's plots of those scans that was corrected."""
    out: dict[tuple[int, int], tuple[str, float]] = {}
    for item in watch.on(KEYS.corrected("R2")):
        p = codec.decode(CorrectedPlot, item.payload)
        if p.scan in scans:
            out[(p.scan, p.plot_id)] = (p.status, item.t_recv - sent[(p.scan, p.plot_id)])
    return out


class Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.count = 0
        self.chars = 0
        self.tracebacks = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1
        self.chars += len(self.format(record))
        self.tracebacks += record.exc_info is not None


@contextmanager
def log_lines() -> Iterator[Lines]:
    handler = Lines()
    root = logging.getLogger()
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        yield handler
    finally:
        root.removeHandler(handler)
        root.setLevel(level)


@pytest.mark.parametrize(
    "capacity", [20_000, 64], ids=["refused as fast as it comes", "its excess shed"]
)
def test_a_flood_on_one_radar_costs_only_that_radar(
    router: str, client: BusSettings, observe, capacity: int
):
    settings = CorrectionSettings(
        references=["T1"], inbox_capacity=capacity, max_clock_skew_s=3600.0
    )
    correction = CorrectionService(settings, client)
    watch = observe(KEYS.corrected("R2"), KEYS.rejected("correction"), KEYS.missed("correction"))
    sent: dict[tuple[int, int], float] = {}
    with Node(client, "feed") as node, running(correction), log_lines() as lines:
        assert node.wait_subscribed(KEYS.radar("R2"), TIMEOUT_S)
        calm, flooded = (
            range(int(RATE_SCANS * 1.5)),
            range(int(RATE_SCANS * 1.5), int(RATE_SCANS * (1.5 + FLOOD_S))),
        )
        stream(node, sent, calm.start, len(calm))  # flood-free: the baseline, in the same run
        assert watch.wait_for(lambda s: len(latencies(watch, sent, calm)) >= len(calm) * CORRECTED)
        logged_before = lines.count

        duplicate = codec.encode(plot("R1", calm.stop - 1, 0, time.time())).decode()
        flooder = subprocess.Popen(
            [
                sys.executable,
                "-c",
                FLOODER,
                router,
                KEYS.radar("R1"),
                str(FLOOD_S),
                str(FLOOD_RATE),
                duplicate,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        stream(node, sent, flooded.start, len(flooded))
        out, _ = flooder.communicate(timeout=TIMEOUT_S)
        flood = int(out)
        want = len(flooded) * CORRECTED
        watch.wait_for(lambda s: len(latencies(watch, sent, flooded)) >= want)
        got = latencies(watch, sent, flooded)
        assert len(got) == want, f"R2 lost {want - len(got)} of {want} plots to R1's flood"
        reasons = Counter(
            codec.decode(CorrectedPlot, s.payload).reason for s in watch.on(KEYS.corrected("R2"))
        )
        assert all(status == "corrected" for status, _ in got.values()), reasons
        before = np.percentile([t for _, t in latencies(watch, sent, calm).values()], 99)
        during = np.percentile([t for _, t in got.values()], 99)
        # Before the fair inbox the same flood put R2 5.6 s behind; a shared 2-core machine may
        # add a second of scheduling, never that.
        assert during < before + 1.5, f"R2's p99 latency {before:.3f} s -> {during:.3f} s"
        print(f"R2 p99 {before * 1e3:.1f} ms calm, {during * 1e3:.1f} ms under a flood of {flood}")

        # Every flood sample is refused or shed, and both are told on the bus: Rejections bounded
        # per key and reason, each counting those held back since the last; Losses for the shed.
        def told(samples: list[Received]) -> bool:
            rejections = [codec.decode(Rejection, p) for p in payloads(watch, KEYS.rejected(""))]
            losses = [codec.decode(Loss, p) for p in payloads(watch, KEYS.missed(""))]
            refused = len(rejections) + sum(r.suppressed for r in rejections)
            shed = sum(x.samples for x in losses if x.cause == "shed")
            counters = correction.counters
            return refused == counters["rejected"] and shed == counters["shed"]

        assert watch.wait_for(told), "a rejection or a loss was not told"
        # (the flooder puts with congestion control DROP: zenoh may drop some on the way)
        assert correction.counters["rejected"] + correction.counters["shed"] >= 0.9 * flood
        assert (correction.counters["shed"] > 0) == (capacity < 1000)  # 64: shorter than a burst
        lost = {codec.decode(Loss, p).key for p in payloads(watch, KEYS.missed(""))}
        assert lost <= {KEYS.radar("R1")}  # only the flood's key lost anything
        rejections = watch.on(KEYS.rejected(""))
        windows = FLOOD_S / REJECTION_INTERVAL_S + 3
        assert len(rejections) <= 2 * (REJECTION_BURST + 1) * windows  # 2 reasons
        # The log stays bounded: a few lines per reason per interval, not a line per sample.
        logged = lines.count - logged_before
        print(f"{logged} log lines, {lines.chars} characters; {dict(correction.counters)}")
        assert logged < 100, f"{logged} lines logged"


class Broken(Service):
    """Fails on every message and in every tick: a bug, as seen from the outside."""

    name = "broken"
    policy = "shed"

    def subscriptions(self) -> list[str]:
        return [KEYS.radar("R9")]

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        raise RuntimeError(f"a bug on {received.key}")

    def tick(self, now: float) -> None:
        raise RuntimeError("a bug in the tick")


def test_tracebacks_are_logged_at_a_bounded_rate_and_every_failure_is_told(client, observe):
    broken = Broken(client, inbox_capacity=10_000)
    watch = observe(KEYS.rejected("broken"))
    n = 300
    with Node(client, "feed") as node, running(broken), log_lines() as lines:
        assert node.wait_subscribed(KEYS.radar("R9"), TIMEOUT_S)
        t0 = time.monotonic()
        for k in range(n):
            node.publish(KEYS.radar("R9"), plot("R9", k, 0, time.time()))

        def told(samples: list[Received]) -> bool:
            rejections = [codec.decode(Rejection, s.payload) for s in samples]
            return len(rejections) + sum(r.suppressed for r in rejections) == n

        assert watch.wait_for(told)
        elapsed = time.monotonic() - t0
    rejections = watch.messages(KEYS.rejected(""), KEYS)
    assert {r.reason for r in rejections} == {"internal_error"}
    assert broken.counters["rejected.internal_error"] == n
    assert broken.counters["internal_error"] > 0  # the ticks failed too
    windows = elapsed // LOG_INTERVAL_S + 1
    # per topic (the message's failure, the tick's): a burst of tracebacks per window, and
    # summaries, however many failures
    assert lines.tracebacks <= 2 * LOG_BURST * windows
    assert lines.count <= 2 * (LOG_BURST + 1) * windows
    assert len(rejections) <= (REJECTION_BURST + 1) * (elapsed // REJECTION_INTERVAL_S + 2)
