"""What a service lost for good is announced on missed/{service}, not only counted."""

from __future__ import annotations

import threading
import time

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, Loss, RadarPlot
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.demo import free_endpoint
from tests.integration.conftest import TIMEOUT_S, Observer, running

KEYS = Keys()


def plots(scan: int, t_s: float) -> list[RadarPlot]:
    """T1 (the reference) and T2, without noise."""
    out = []
    for i in range(2):
        r, b = cartesian_to_polar([20_000.0, 30_000.0 + 400.0 * i])
        out.append(
            RadarPlot(
                sensor_id="R1",
                scan=scan,
                plot_id=i,
                t_s=t_s,
                target_id=f"T{i + 1}",
                range_m=float(r),
                bearing_rad=float(b),
                sigma_range_m=50.0,
                sigma_bearing_rad=0.0005,
            )
        )
    return out


def losses(watch: Observer) -> list[Loss]:
    return watch.messages(KEYS.missed(""), KEYS)


def test_scans_the_correction_never_saw_are_announced(client, observe):
    watch = observe(KEYS.missed("**"))
    correction = CorrectionService(CorrectionSettings(references=["T1"]), client)
    with Node(client, "feed") as feed, running(correction):
        assert feed.wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
        t0 = time.time()
        for scan in [*range(10), *range(20, 30)]:
            t_s = t0 + 0.1 * scan  # stamped as a radar of 0.1 s scans: the gap is 1 s long
            feed.publish(
                KEYS.gps("T1"), GpsFix(target_id="T1", t_s=t_s, x_m=20e3, y_m=30e3, sigma_m=1.0)
            )
            for p in plots(scan, t_s):
                feed.publish(KEYS.radar("R1"), p)
        assert watch.wait_for(lambda s: len(s) >= 1)
        time.sleep(0.5)  # nothing more should come: one gap, one announcement
    [loss] = losses(watch)
    assert (loss.cause, loss.key, loss.first_scan, loss.last_scan, loss.samples) == (
        "scans_skipped",
        KEYS.radar("R1"),
        10,
        19,
        10,
    )
    assert loss.service == "correction"


def test_samples_zenoh_could_not_recover_are_announced():
    """A router outage while the feed goes on, its publisher caching only its last sample: the
    correction's subscriber recovers that one when the router is back, and announces the rest."""
    endpoint = free_endpoint()
    client = BusSettings(mode="client", connect=[endpoint], recovery_cache=1)
    router_settings = BusSettings(mode="router", listen=[endpoint], connect=[])
    correction = CorrectionService(CorrectionSettings(references=["T1"]), client)
    router = Node(router_settings, "router").__enter__()
    sent = 0

    def publish(scans: range) -> None:
        nonlocal sent
        for scan in scans:
            for p in plots(scan, time.time()):
                feed.publish(KEYS.radar("R1"), p)
                sent += 1

    try:
        with Node(client, "feed") as feed, Node(client, "observer") as observer:
            watch = Observer(observer, KEYS.missed("**"))
            with running(correction):
                assert feed.wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
                publish(range(5))
                assert correction.wait_until(
                    lambda: correction.counters["received"] == sent, TIMEOUT_S
                )
                router.close()
                publish(range(5, 15))  # nobody hears these; the publisher keeps the last one
                router = Node(router_settings, "router").__enter__()

                def announced(samples: list) -> bool:
                    got = sum(x.samples for x in losses(watch) if x.cause == "unrecovered")
                    return got > 0 and got == correction.counters["missed"]

                assert watch.wait_for(announced), (dict(correction.counters), losses(watch))
                lost = sent - correction.counters["received"]
    finally:
        router.close()
    [loss] = losses(watch)
    assert (loss.cause, loss.key, loss.samples, loss.service) == (
        "unrecovered",
        KEYS.radar("R1"),
        lost,
        "correction",
    )
    assert lost == 20 - 1 and loss.source  # all but the one the cache held


def test_a_subscriber_that_starts_mid_stream_gets_the_history_then_the_stream_in_order(client):
    """A feed streams plots while a subscriber starts: what the publisher had cached comes as
    history, then what it sent meanwhile and after, each plot once and in order. (With zenoh's
    query of each publisher it detects, a plot that came between the end of the first history
    query and the end of that one went first, and the history before it was dropped.)"""
    scans = 2_000
    with Node(client, "feed") as feed, Node(client, "observer") as observer:
        started = threading.Event()

        def stream() -> None:
            for scan in range(scans):
                for p in plots(scan, float(scan)):
                    feed.publish(KEYS.radar("R1"), p)
                if scan == 50:
                    started.set()

        thread = threading.Thread(target=stream)
        thread.start()
        try:
            assert started.wait(TIMEOUT_S)
            watch = Observer(observer, KEYS.radar("R1"))
        finally:
            thread.join(TIMEOUT_S)

        def ended(samples: list[Received]) -> bool:
            p = codec.decode(RadarPlot, samples[-1].payload) if samples else None
            return p is not None and (p.scan, p.plot_id) == (scans - 1, 1)

        assert watch.wait_for(ended)
        got = [codec.decode(RadarPlot, x.payload) for x in watch.samples]
    assert [(p.scan, p.plot_id) for p in got] == [(k, i) for k in range(scans) for i in range(2)]
