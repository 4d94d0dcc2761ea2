"""`errxfer record` and `errxfer replay`: the bus to a file and back, timing kept.

The recorder subscribes to everything under the root and writes each sample as it came (key,
receive time, encoding, payload), bad input included; it pushes back rather than drop. It takes
no history from the publishers' caches: a recording starts when it starts. The replay publishes a
recording's samples under the replaying bus's root, at their recorded pace (or F times faster,
or as fast as the bus takes them), by default only the feeds (radar, scans, GPS, truth), so that a
field recording can be rerun through another calibration.
"""

from __future__ import annotations

import threading
from collections import Counter
from pathlib import Path
from typing import IO

from errxfer.schemas.keys import Keys, Parsed
from errxfer.schemas.messages import Message
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.lifecycle import paced
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.recording import format as fmt

FEEDS = frozenset({"radar", "radar_scan", "gps", "truth"})


class RecorderService(Service):
    """Everything under the root, raw, one line each, into `out`."""

    name = "recorder"
    policy = "shed"

    def __init__(
        self,
        out: IO[str],
        bus: BusSettings,
        stop: threading.Event,
        limit: int | None = None,
        inbox_capacity: int = 100_000,
    ) -> None:
        super().__init__(bus.model_copy(update={"history_s": 0.0}), inbox_capacity)
        self.out = out
        self.stop = stop
        self.limit = limit
        self.written = 0
        out.write(fmt.header(bus.root) + "\n")

    def subscriptions(self) -> list[str]:
        return [self.keys.everything()]

    def describe(self) -> str:
        return f"{super().describe()}; writes {getattr(self.out, 'name', 'a stream')}"

    def take(self, item: Received, now: float) -> None:
        if self.limit is not None and self.written >= self.limit:
            return
        self.out.write(fmt.to_line(fmt.Record(now, item.key, item.encoding, item.payload)) + "\n")
        self.written += 1
        self.node.counters["recorded"] += 1
        if self.written == self.limit:
            self.stop.set()

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        raise NotImplementedError("the recorder takes raw samples")

    def tick(self, now: float) -> None:
        self.out.flush()

    def finish(self) -> None:
        self.out.flush()


def kind_of(keys: Keys, key: str) -> str:
    """A recorded key's kind ("unknown" for a key outside the recording's root)."""
    parsed = keys.parse(key)
    return parsed.kind if parsed is not None else "unknown"


def replay(
    path: Path,
    bus: BusSettings,
    stop: threading.Event,
    speed: float | None = 1.0,
    kinds: frozenset[str] | None = FEEDS,
    wait_for: tuple[str, ...] = (),
    wait_timeout_s: float = 30.0,
) -> Counter[str]:
    """Publish a recording; `speed` F paces it at F times its recorded pace, None as fast as the
    bus takes it (BLOCK: nothing dropped); `kinds` None replays every kind. Waits first until a
    service of each name in `wait_for` is alive. Returns the samples published per kind."""
    root, records = fmt.read(path)
    source = Keys(root)
    published: Counter[str] = Counter()
    with Node(bus, "replay", serve_metrics=True) as node:
        node.declare_alive()
        chosen_kinds = "every kind" if kinds is None else ", ".join(sorted(kinds))
        node.announce(f"replays {path} (recorded under {root}): {chosen_kinds}")
        node.wait_for_services(wait_for, wait_timeout_s)
        chosen = ((kind_of(source, r.key), r) for r in records)
        wanted = ((k, r) for k, r in chosen if kinds is None or k in kinds)
        for kind, record in paced(wanted, lambda kr: kr[1].t_s, speed, stop):
            node.publish_raw(bus.root + record.key[len(root) :], record.payload, record.encoding)
            published[kind] += 1
    return published
