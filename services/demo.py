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

import numpy as np

from errxfer.schemas.messages import BiasState
from errxfer.schemas.scenario import Bias, Scenario, SensorSpec
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.metrics import ESTIMATORS
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.scenario import truth_states
from errxfer.services.simulator.service import publish_feed
from errxfer.services.simulator.theory import floor_rmse_m
from errxfer.services.sites import scenario_sites
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from errxfer.services.viewer.scene import Scene, extent_of
from errxfer.services.viewer.service import ViewerService, ViewerSettings, WebViewer

log = logging.getLogger(__name__)


def free_endpoint() -> str:
    """tcp/127.0.0.1:<a port free just now>."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


# The bias `errxfer demo` injects when its scenario gives none, so that the view shows the method
# learning it: a range offset and a bearing bias; for a bias model also a range gain and a clock
# offset, over 600 scans unless told (on the paper's path 200 scans resolve neither).
DEMO_BIAS = Bias(range_m=150.0, bearing_rad=0.002)
DEMO_BIAS_MODEL = {"range_gain": 0.002, "time_offset_s": 0.5}
DEMO_BIAS_MODEL_STEPS = 600


def with_demo_bias(scenario: Scenario) -> Scenario:
    """The scenario with `DEMO_BIAS` (and, with the bias_model calibrator, `DEMO_BIAS_MODEL`
    and, unless its steps are given, `DEMO_BIAS_MODEL_STEPS`) when it sets no bias of its own,
    neither `bias` nor `sensors`."""
    given = scenario.model_fields_set
    if given & {"bias", "sensors"}:
        return scenario
    data = scenario.model_dump(exclude_unset=True) | {"bias": DEMO_BIAS.model_dump()}
    if scenario.calibrator.kind == "bias_model":
        data["bias"] |= DEMO_BIAS_MODEL
        data.setdefault("steps", DEMO_BIAS_MODEL_STEPS)
    return Scenario.model_validate(data)


def injected_bias(sensor: SensorSpec) -> dict[str, float]:
    """A simulated sensor's bias, by the viewer's channel keys (`viewer.scene.CHANNELS`)."""
    b = sensor.bias
    out = {
        "range_m": b.range_m,
        "bearing_rad": b.bearing_rad,
        "range_gain": b.range_gain,
        "time_offset_s": b.time_offset_s,
    }
    if sensor.elevation:
        out["elevation_rad"] = b.elevation_rad
    return out


def scene(scenario: Scenario) -> Scene:
    """What the viewer knows of the scenario beforehand: the extent of its targets' paths and
    sites, its references, the injected bias and each other target's random-error floor."""
    _, truth = truth_states(scenario)
    sites = [(s.site.x_m, s.site.y_m) for s in scenario.sensor_specs]
    return Scene(
        extent_m=extent_of(np.concatenate([truth[..., :2].reshape(-1, 2), sites])),
        references=frozenset(t.id for t in scenario.targets if t.reference),
        injected={s.id: injected_bias(s) for s in scenario.sensor_specs},
        floor_m=floor_rmse_m(scenario),
    )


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
    references: list[str]
    floor_m: dict[str, float]

    def to_json(self) -> dict[str, object]:
        return {
            "scans": self.scans,
            "rmse_position_m": self.rmse_position_m,
            "published": dict(sorted(self.published.items())),
            "rejected": self.rejected,
            "wall_s": round(self.wall_s, 3),
            "drained": self.drained,
            "rmse_position_m_per_target": self.per_target,
            "references": self.references,
            "rmse_floor_m": self.floor_m,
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
    web: WebViewer | None = None,
) -> DemoResult:
    """Stream the scenario through the pipeline and score it. `web`: a web viewer the caller
    started and ends (it outlives the run); without one, `viewer.serve_web` serves its own."""
    stop = stop or threading.Event()
    endpoint = listen or free_endpoint()
    router = BusSettings(mode="router", listen=[endpoint], connect=[], root=root)
    # One process: its services serve no metrics (they would all ask for the same port).
    client = BusSettings(mode="client", connect=[endpoint], root=root, metrics_port=None)
    start = time.monotonic()
    correction = CorrectionService(CorrectionSettings.from_scenario(scenario), client, "demo")
    tracker = TrackerService(TrackerSettings.from_scenario(scenario), client, "demo")
    on_its_clock = {"max_clock_skew_s": None}  # the scenario's, as the correction's
    settings = (viewer or ViewerSettings()).model_copy(
        update=scenario_sites(scenario) | on_its_clock
    )
    view = ViewerService(settings, client, "demo", scene(scenario), web)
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
    the_scene = view.scene
    others = {t.id for t in scenario.targets} - the_scene.references
    return DemoResult(
        scans=scenario.steps,
        wall_s=time.monotonic() - start,
        published=published,
        rejected=sum(s.counters.get("rejected", 0) for s in services),
        rmse_position_m=view.scores.pooled(others),
        per_target=view.scores.table(),
        drained=drained,
        bias={s: correction.engine.bias_state(s) for s in correction.engine.sensors},
        references=sorted(the_scene.references),
        floor_m=dict(the_scene.floor_m),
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
    """The RMSE of every target per estimator, its random-error floor, the references marked;
    the `others` row pools the non-references when there are several."""
    columns = [*ESTIMATORS, "floor"]
    head = f"{'target':>10} | " + " | ".join(f"{e:>12}" for e in columns)
    rows = [
        "position RMSE from the stream against truth, m",
        "(raw: the radar's plots; corrected: eq. (13); kf_*: a Kalman filter of each;"
        " floor: the correction's random-error floor)",
        head,
        "-" * len(head),
    ]

    def cells(values: dict[str, float | None]) -> str:
        return " | ".join(
            f"{values[e]:12.2f}" if values.get(e) is not None else f"{'-':>12}" for e in columns
        )

    for target, values in result.per_target.items():
        name = f"{target} (ref)" if target in result.references else target
        floor = result.floor_m.get(target)
        rows.append(f"{name:>10} | {cells({**values, 'floor': floor})}")
    others = [t for t in result.per_target if t not in result.references]
    if len(others) > 1:
        rows.append(f"{'others':>10} | {cells(dict(result.rmse_position_m))}")
    rows.append("(ref): a reference target, its error known from GPS; it is not corrected")
    return "\n".join(rows)


def write_json(result: DemoResult, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result.to_json(), indent=2) + "\n", encoding="utf-8")
