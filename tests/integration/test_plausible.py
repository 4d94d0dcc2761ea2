"""Schema-valid but implausible input through the real correction service on real zenoh: each
finding of issue 11 answered with its Rejection, no sensor stopped, nothing good lost, and the
snapshot written after an attack restoring into a fresh service that corrects.

The good stream is tests/attacks.py's (two radars, a labelled reference with GPS), stamped near
the wall clock: the service runs with its deployed defaults, the clock check on.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections import Counter
from pathlib import Path

import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.correction.service import CorrectionService
from tests import attacks
from tests.integration.conftest import TIMEOUT_S, Observer, running

Item = tuple[str, bytes, bool]  # key, payload, good


def publish(node: Node, items: list[Item], cached: bool = True) -> None:
    """Good items as the feeds publish them (cached for recovery); bad ones too, or with
    `cached` False by a plain put of the same session (in order, and never delivered again)."""
    for key, payload, good in items:
        if good or cached:
            node.publish_raw(key, payload, "application/json")
        else:
            node.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def corrected(observer: Observer, keys: Keys) -> dict[tuple[str, int, int, float], dict]:
    docs = [json.loads(s.payload) for s in observer.on(keys.corrected(""))]
    return {(d["sensor_id"], d["scan"], d["plot_id"], d["t_s"]): d for d in docs}


def good_keys(messages: list[RadarPlot | GpsFix]) -> set[tuple[str, int, int, float]]:
    return {
        (m.sensor_id, m.scan, m.plot_id, m.t_s)
        for m in messages
        if isinstance(m, RadarPlot) and m.target_id == "T2"
    }


def wait_subscribed(node: Node, keys: Keys) -> None:
    """Until the service's subscriptions reach every key fed (what is put before that would
    come only through recovery, later than the rest)."""
    for key in (keys.radar("R1"), keys.radar("R2"), keys.gps("T1")):
        assert node.wait_subscribed(key, TIMEOUT_S)


def rejected(observer: Observer, keys: Keys) -> Counter[str]:
    """Rejections by reason, each with the ones its bounded rate suppressed before it."""
    out: Counter[str] = Counter()
    for s in observer.on(keys.rejected("")):
        doc = json.loads(s.payload)
        out[doc["reason"]] += 1 + doc["suppressed"]
    return out


def wait_answered(
    observer: Observer, keys: Keys, wanted: set, rejections: int = 0, timeout_s: float = TIMEOUT_S
) -> None:
    def done(_: object) -> bool:
        return wanted <= set(corrected(observer, keys)) and (
            rejected(observer, keys).total() >= rejections
        )

    assert observer.wait_for(done, timeout_s), (
        f"{len(wanted - set(corrected(observer, keys)))} good plots never answered: "
        f"{sorted(wanted - set(corrected(observer, keys)))[:5]}; rejections "
        f"{rejected(observer, keys)}"
    )


def test_each_finding_is_rejected_on_the_bus_and_no_sensor_stops(client: BusSettings):
    start = time.time() - 30.0
    stream = attacks.good_stream(start, 24)
    at = next(i for i, m in enumerate(stream) if m.t_s >= start + 10.0)
    t10 = stream[at].t_s
    fix = next(m for m in reversed(stream[:at]) if isinstance(m, GpsFix))
    plot = next(
        m for m in reversed(stream[:at]) if isinstance(m, RadarPlot) and m.sensor_id == "R1"
    )
    keys = Keys()
    raw = json.loads(codec.encode(plot))
    bad: list[tuple[str, bytes, str]] = [  # key, payload, the reason it must get
        (keys.gps("T1"), codec.encode(fix.model_copy(update={"x_m": 0.0, "y_m": 0.0})), "at_site"),
        (
            keys.gps("T1"),
            codec.encode(
                fix.model_copy(update={"t_s": fix.t_s + 0.01, "x_m": 3003.0, "y_m": -1996.0})
            ),
            "at_site",
        ),
        (keys.gps("T1"), codec.encode(fix.model_copy(update={"t_s": 9.9e9})), "clock_skew"),
        (
            keys.gps("T1"),
            codec.encode(fix.model_copy(update={"t_s": fix.t_s + 0.02, "x_m": 70_000.0})),
            "implausible_speed",
        ),
        *[
            (
                keys.gps("T1"),
                codec.encode(fix.model_copy(update={"t_s": t10 + 60.0 + 0.1 * i})),
                "time_jump",  # all at once: never taken for a clock change
            )
            for i in range(600)
        ],
        (
            keys.radar("R1"),
            codec.encode(plot.model_copy(update={"t_s": time.time() - 3600})),
            "clock_skew",
        ),
        (keys.radar("R1"), codec.encode(plot.model_copy(update={"scan": 10**15})), "scan_jump"),
        (
            keys.radar("R2"),
            json.dumps({**raw, "sensor_id": "R2", "plot_id": "902"}).encode(),
            "wrong_type",
        ),
        (
            keys.radar("R2"),
            json.dumps({**raw, "sensor_id": "R2", "plot_id": 903.0}).encode(),
            "wrong_type",
        ),
    ]
    text = plot.model_copy(update={"plot_id": 904})
    expected = Counter(reason for _, _, reason in bad if reason) + Counter(wrong_encoding=1)
    observer_node = Node(client, "observer").__enter__()
    try:
        watch = Observer(observer_node, keys.corrected("**"), keys.rejected("**"))
        correction = CorrectionService(attacks.settings(), client)
        with running(correction), Node(client, "feeder") as feeder:
            wait_subscribed(feeder, keys)
            good = [(k, p, True) for k, p, _ in attacks.interleave(stream, [], keys)]
            publish(feeder, good[:at])
            publish(feeder, [(k, p, False) for k, p, _ in bad])
            feeder.publish_raw(keys.radar("R1"), codec.encode(text), "text/plain")
            publish(feeder, good[at:])
            wait_answered(watch, keys, good_keys(stream), sum(expected.values()))
        got = corrected(watch, keys)
        reasons = rejected(watch, keys)
    finally:
        observer_node.close()
    assert reasons == expected
    for key in good_keys(stream):
        if key[3] >= t10 + 2.0:  # two scans after the attack: every good plot corrected
            assert got[key]["status"] == "corrected", (got[key]["scan"], got[key]["reason"])
    assert (plot.sensor_id, 10**15, plot.plot_id, plot.t_s) not in got  # the forged plot: not out
    assert ("R1", text.scan, 904, text.t_s) not in got


Stream = list[RadarPlot | GpsFix]


def parts(start: float) -> tuple[Stream, Stream, Stream]:
    """The good stream from `start`: the scans attacked, those after, and those a fresh service
    started from the snapshot gets. Stamped when the example runs, not when this module is
    imported: the service checks them against its clock."""
    stream = attacks.good_stream(start, 36)
    return (
        [m for m in stream if m.t_s < start + 12],
        [m for m in stream if start + 12 <= m.t_s < start + 24],
        [m for m in stream if m.t_s >= start + 24],
    )


SHAPE = parts(0.0)[0]  # what the attacks are drawn over: positions, the same at any start
EXAMPLE = iter(range(1_000_000))


@settings(
    max_examples=12,
    deadline=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],  # a failure is shown, not shrunk
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.lists(attacks.recipes(SHAPE), min_size=1, max_size=80))
def test_after_implausible_messages_the_real_service_corrects_and_its_snapshot_restores(
    router: str, recipes: list[attacks.Recipe]
):
    """Any mix of implausible messages in the first 12 scans, through real sessions: afterwards
    every good plot was answered (none lost), from two scans after the attack all are
    `corrected`, and a fresh service started on the snapshot corrects the next ones at once."""
    start = time.time() - 40.0
    part1, part2, part3 = parts(start)
    assert len(part1) == len(SHAPE)
    bus = BusSettings(mode="client", connect=[router], root=f"plausible{next(EXAMPLE)}")
    keys = Keys(bus.root)
    state_dir = Path(tempfile.mkdtemp(prefix="errxfer-plausible-"))
    # The attacks are not cached: zenoh's recovery would deliver them again to the restarted
    # service, where a forged time (40 s ahead of a stream compressed 50-fold in time) has
    # become plausible: a live stream's time runs with the clock's.
    with Node(bus, "observer") as observer_node, Node(bus, "feeder") as feeder:
        watch = Observer(observer_node, keys.corrected("**"), keys.rejected("**"))
        first = CorrectionService(attacks.settings(state_dir=state_dir), bus, "a")
        with running(first):
            wait_subscribed(feeder, keys)
            publish(feeder, attacks.interleave(part1, recipes, keys), cached=False)
            publish(feeder, attacks.interleave(part2, [], keys))
            wait_answered(watch, keys, good_keys(part1 + part2), timeout_s=10.0)
        got = corrected(watch, keys)
        for key in good_keys(part2):
            if key[3] >= start + 14:
                assert got[key]["status"] == "corrected", (got[key]["scan"], got[key]["reason"])
        second = CorrectionService(attacks.settings(state_dir=state_dir), bus, "a")
        with running(second):
            assert second.engine.sensors.keys() >= {"R1", "R2"}  # restored
            wait_subscribed(feeder, keys)
            publish(feeder, attacks.interleave(part3, [], keys))
            wait_answered(watch, keys, good_keys(part3), timeout_s=10.0)
        got = corrected(watch, keys)
        rejected = {json.loads(s.payload)["payload_prefix"] for s in watch.on(keys.rejected(""))}
    statuses = {(got[k]["status"], got[k]["reason"]) for k in good_keys(part3)}
    assert statuses == {("corrected", None)}, sorted(statuses, key=str)[:3]
    assert not rejected & {codec.prefix(codec.encode(m)) for m in part3}
