"""The simulator streams a scenario of several references over real zenoh on 127.0.0.1."""

from __future__ import annotations

import threading
from collections import Counter

from errxfer.schemas import GpsFix, RadarPlot, Scenario
from errxfer.schemas.keys import Keys
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import publish_feed
from tests.integration.conftest import TIMEOUT_S
from tests.unit.test_simulator import SQUARE

KEYS = Keys()


def test_every_references_gps_and_every_targets_plots_arrive_on_their_keys(client, observe):
    scenario = Scenario(steps=6, targets=SQUARE, feed={"truth": False})
    watch = observe(KEYS.gps("**"), KEYS.radar("**"))
    watch.node.declare_alive()  # publish_feed waits for the observer's subscriptions
    sent = publish_feed(scenario, 3, client, threading.Event(), wait_for=("observer",))
    want = feed(scenario, 3)
    assert sent == Counter(gps=sum(isinstance(m, GpsFix) for m in want), radar=6 * len(SQUARE))
    assert watch.wait_for(lambda s: len(s) >= len(want), TIMEOUT_S), len(watch.samples)
    got_gps = watch.messages(KEYS.gps(""), KEYS)
    got_plots = watch.messages(KEYS.radar(""), KEYS)
    assert {f.target_id for f in got_gps} == {"A", "B", "C", "D"}
    assert got_gps == [m for m in want if isinstance(m, GpsFix)]
    assert got_plots == [m for m in want if isinstance(m, RadarPlot)]
    per_key = Counter(s.key for s in watch.on(KEYS.gps("")))
    assert set(per_key.values()) == {len(got_gps) // 4}
    assert set(per_key) == {KEYS.gps(t) for t in "ABCD"}
