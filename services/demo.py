"""`errxfer demo`: the whole pipeline on one machine, and the RMSE table of what was streamed.

An embedded zenoh router listens on 127.0.0.1 (other processes may attach with `--listen`); the
correction service, the tracker and the viewer each run on their own client session, in threads
of this process; the simulator streams the scenario at `speed` times real time. When the stream is
over and the services have drained it, the viewer's scoreboard gives the table.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from errxfer.schemas.messages import BiasState
from errxfer.schemas.scenario import Scenario
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.metrics import ESTIMATORS
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.service import publish_feed
from errxfer.services.sites import scenario_sites
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from errxfer.services.viewer.service import ViewerService, ViewerSettings

log = logging.getLogger(__name__)


def free_endpoint() -> str:
    """tcp/127.0.0.1:<a port free just now>."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@dataclass
class DemoResult:
    scans: int
    wall_s: float
    published: Counter[str]
    rejected: int
    rmse_position_m: dict[str, float | None]
    per_target: dict[str, dict[str, float]]
    drained: bool
    bias: dict[str, BiasState]

    def to_json(self) -> dict[str, object]:
        return {
            "scans": self.scans,
            "rmse_position_m": self.rmse_position_m,
            "published": dict(sorted(self.published.items())),
            "rejected": self.rejected,
            "wall_s": round(self.wall_s, 3),
            "drained": self.drained,
            "rmse_position_m_per_target": self.per_target,
            "bias": {s: b.model_dump(mode="json") for s, b in self.bias.items()},
        }


def run_demo(
    scenario: Scenario,
    seed: int = 0,
    speed: float | None = 20.0,
    listen: str | None = None,
    viewer: ViewerSettings | None = None,
    root: str = "errxfer",
    stop: threading.Event | None = None,
    drain_timeout_s: float = 30.0,
) -> DemoResult:
    stop = stop or threading.Event()
    endpoint = listen or free_endpoint()
    router = BusSettings(mode="router", listen=[endpoint], connect=[], root=root)
    # One process: its services serve no metrics (they would all ask for the same port).
    client = BusSettings(mode="client", connect=[endpoint], root=root, metrics_port=None)
    start = time.monotonic()
    correction = CorrectionService(CorrectionSettings.from_scenario(scenario), client, "demo")
    tracker = TrackerService(TrackerSettings.from_scenario(scenario), client, "demo")
    view = ViewerService(
        (viewer or ViewerSettings()).model_copy(update=scenario_sites(scenario)), client, "demo"
    )
    services: list[Service] = [correction, tracker, view]
    halts = [threading.Event() for _ in services]
    with Node(router, "router", "demo") as hub:
        hub.declare_alive()
        threads = []
        try:
            for service, halt in zip(services, halts, strict=True):
                ready = threading.Event()
                thread = threading.Thread(target=service.run, args=(halt, ready), name=service.name)
                thread.start()
                threads.append(thread)
                if not ready.wait(20.0):
                    raise TimeoutError(f"{service.name} did not start")
            published = publish_feed(
                scenario, seed, client, stop, speed, wait_for=("correction", "tracker", "viewer")
            )
            drained = _drain(correction, tracker, view, published, stop, drain_timeout_s)
        finally:
            # Downstream first: the viewer asks the correction for its last state as it stops.
            for halt, thread in reversed(list(zip(halts, threads, strict=False))):
                halt.set()
                thread.join(15.0)
    published.update(_published(correction) + _published(tracker) + _published(view))
    others = {t.id for t in scenario.others}
    return DemoResult(
        scans=scenario.steps,
        wall_s=time.monotonic() - start,
        published=published,
        rejected=sum(s.counters.get("rejected", 0) for s in services),
        rmse_position_m=view.scores.pooled(others),
        per_target=view.scores.table(),
        drained=drained,
        bias={s: correction.engine.bias_state(s) for s in correction.engine.sensors},
    )


def _published(service: Service) -> Counter[str]:
    return Counter(
        {
            k.removeprefix("published."): v
            for k, v in service.counters.items()
            if k.startswith("published.")
        }
    )


def _drain(
    correction: CorrectionService,
    tracker: TrackerService,
    view: ViewerService,
    sent: Counter[str],
    stop: threading.Event,
    timeout_s: float,
) -> bool:
    """Wait (on each service's progress) until every service has taken what it was sent."""
    deadline = time.monotonic() + timeout_s

    def until(service: Service, done: Callable[[], bool]) -> bool:
        left = max(0.0, deadline - time.monotonic())
        return service.wait_until(lambda: stop.is_set() or done(), left) and not stop.is_set()

    radar, gps = sent["radar"], sent["gps"]
    ok = until(
        correction,
        lambda: correction.counters.get("received", 0) >= radar + gps and correction.engine.idle(),
    )
    corrected = correction.counters.get("published.corrected", 0)
    ok &= until(tracker, lambda: tracker.counters.get("received", 0) >= radar + corrected)
    tracks = tracker.counters.get("published.tracks", 0)
    expected = sum(sent.values()) + corrected + tracks
    ok &= until(view, lambda: sum(view.seen.values()) >= expected - view.inbox.dropped)
    return ok


def table(result: DemoResult) -> str:
    head = f"{'target':>8} | " + " | ".join(f"{e:>12}" for e in ESTIMATORS)
    rows = ["position RMSE from the stream, m", head, "-" * len(head)]
    for target, values in result.per_target.items():
        cells = " | ".join(
            f"{values[e]:12.2f}" if e in values else f"{'-':>12}" for e in ESTIMATORS
        )
        rows.append(f"{target:>8} | {cells}")
    pooled = " | ".join(
        f"{v:12.2f}" if v is not None else f"{'-':>12}" for v in result.rmse_position_m.values()
    )
    rows.append(f"{'others':>8} | {pooled}")
    return "\n".join(rows)


def write_json(result: DemoResult, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result.to_json(), indent=2) + "\n", encoding="utf-8")
