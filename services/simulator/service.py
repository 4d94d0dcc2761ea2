"""`errxfer simulate`: a Scenario published the way live feeds arrive."""

from __future__ import annotations

import threading
from collections import Counter

from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot, TruthState
from errxfer.schemas.scenario import Scenario
from errxfer.services.bus.lifecycle import paced
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.simulator.feed import feed


def key_of(keys: Keys, message: RadarPlot | GpsFix | TruthState) -> str:
    if isinstance(message, RadarPlot):
        return keys.radar(message.sensor_id)
    if isinstance(message, GpsFix):
        return keys.gps(message.target_id)
    if isinstance(message, TruthState):
        return keys.truth(message.target_id)
    raise TypeError(f"the simulator does not publish {type(message).__name__}")


def publish_feed(
    scenario: Scenario,
    seed: int,
    bus: BusSettings,
    stop: threading.Event,
    speed: float | None = None,
    wait_for: tuple[str, ...] = (),
    wait_timeout_s: float = 30.0,
) -> Counter[str]:
    """Publish the scenario's feed; `speed` F paces it at F times real time, None as fast as the
    bus takes it (congestion control BLOCK: nothing dropped). Waits first until a service of each
    name in `wait_for` is alive. Returns the number of messages published per key kind."""
    messages = feed(scenario, seed)
    keys = Keys(bus.root)
    with Node(bus, "simulator", serve_metrics=True) as node:
        node.declare_alive()
        pace = "as fast as the bus takes them" if speed is None else f"at {speed:g}x real time"
        node.announce(
            f"publishes {len(messages)} messages of {len(scenario.sensor_specs)} sensor(s) and"
            f" {len(scenario.targets)} targets under {keys.radar()}, {keys.gps()},"
            f" {keys.truth()}, {pace}"
        )
        node.wait_for_services(wait_for, wait_timeout_s)
        for message in paced(messages, lambda m: m.t_s, speed, stop):
            node.publish(key_of(keys, message), message)
        return Counter(
            {
                k.removeprefix("published."): v
                for k, v in node.counters.items()
                if k.startswith("published.")
            }
        )
