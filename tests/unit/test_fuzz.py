"""Property-based fuzzing of the decoders and of the correction service's handler.

Over 10,000 generated payloads: every bad one gives a Rejection with a specific reason and a
count, no exception escapes, and the good messages around them are corrected exactly as without
them. The handler runs as in the service, behind a stand-in for its bus node that keeps what
was published and rejected (a unit test needs no network; the integration tests use real zenoh).
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Iterable

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario, codec, columns
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import Message, Rejection
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.settings import BusSettings
from errxfer.services.correction import snapshot
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import key_of
from tests import attacks

KEYS = Keys()
NOW = time.time()
SCENARIO = Scenario.model_validate({"steps": 8, "feed": {"start_s": NOW - 100.0}})
GOOD = feed(SCENARIO, 3)
SPECIFIC = {
    "invalid_json",
    "missing_field",
    "unknown_field",
    "not_finite",
    "out_of_range",
    "bad_identifier",
    "too_long",
    "not_an_object",
    "unknown_schema_version",
    "wrong_type",
    "too_large",
    "schema",
    "clock_skew",
    "key_mismatch",
}


class StandInNode:
    """What CorrectionService needs of its Node, keeping what was published and rejected."""

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self.published: list[tuple[str, Message]] = []
        self.rejections: list[Rejection] = []

    def publish(self, key: str, message: Message) -> None:
        self.published.append((key, message))

    def publish_raw(self, key: str, payload: bytes, encoding: str) -> None:
        model = Keys().schema(key)
        assert model is not None
        message = columns.decode_sample(model, payload, encoding)
        assert isinstance(message, Message)
        self.published.append((key, message))

    def publish_many(self, key: str, payloads: Iterable[bytes], encoding: str) -> None:
        for payload in payloads:
            self.publish_raw(key, payload, encoding)

    def token(self, key: str) -> str:
        return key

    def drop(self, entity: object) -> None:
        pass

    def lost_scans(self, key: str, first_scan: int, last_scan: int) -> None:
        self.counters["announced.scans_skipped"] += last_scan - first_scan + 1

    def reject(
        self, received: Received, reason: str, detail: str, exc_info: bool = False
    ) -> Rejection:
        self.counters["rejected"] += 1
        self.counters[f"rejected.{reason}"] += 1
        r = Rejection(
            service="correction",
            key=received.key,
            reason=reason,
            detail=detail[:2000],
            payload_prefix=codec.prefix(received.payload),
            payload_bytes=len(received.payload),
            t_s=received.t_recv,
        )
        self.rejections.append(r)
        return r


def service() -> tuple[CorrectionService, StandInNode]:
    svc = CorrectionService(
        CorrectionSettings.from_scenario(SCENARIO, max_clock_skew_s=3600.0), BusSettings()
    )
    node = StandInNode()
    svc._node = node  # type: ignore[assignment]
    return svc, node


def run(items: list[tuple[str, bytes]]) -> tuple[list[CorrectedPlot], StandInNode]:
    svc, node = service()
    for i, (key, payload) in enumerate(items):
        svc.take(Received(key, payload, codec.DEFAULT_ENCODING, NOW + i * 1e-4), NOW + i * 1e-4)
        svc.tick(NOW + i * 1e-4)
    svc.tick(NOW + 1e6)
    return [m for _, m in node.published if isinstance(m, CorrectedPlot)], node


GOOD_ITEMS = [(key_of(KEYS, m), codec.encode(m)) for m in GOOD if isinstance(m, RadarPlot | GpsFix)]
CLEAN, _ = run(GOOD_ITEMS)
PLOT = next(m for m in GOOD if isinstance(m, RadarPlot)).model_dump()
FIX = next(m for m in GOOD if isinstance(m, GpsFix)).model_dump()

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
junk = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    finite,
    st.text(max_size=20),
    st.lists(st.integers(), max_size=3),
)


@st.composite
def bad_payload(draw: st.DrawFn) -> tuple[str, bytes]:
    """An invalid payload on a radar or GPS key."""
    base, key = draw(st.sampled_from([(PLOT, KEYS.radar("R1")), (FIX, KEYS.gps("T1"))]))
    doc = dict(base)
    kind = draw(
        st.sampled_from(
            [
                "bytes",
                "text",
                "wrong_type",
                "missing",
                "extra",
                "nan",
                "inf",
                "negative_range",
                "bearing",
                "sigma",
                "version",
                "oversized",
                "future",
                "past",
                "id",
                "array",
                "key",
            ]
        )
    )
    if kind == "bytes":
        raw = draw(st.binary(max_size=200))
        return key, raw if not raw.startswith(b"{") else b"x" + raw
    if kind == "text":
        return key, draw(st.sampled_from([b"", b"{", b"null", b"[1,2", b'{"a":}', b"\xff\xfe"]))
    field = draw(st.sampled_from(sorted(k for k in doc if k != "schema_version")))
    if kind == "wrong_type":
        doc[field] = draw(junk)
    elif kind == "missing":
        if field == "target_id" and base is PLOT:  # optional on a plot
            field = "range_m"
        doc.pop(field)
    elif kind == "extra":
        doc[draw(st.text(min_size=1, max_size=8).filter(lambda k: k not in doc))] = draw(junk)
    elif kind in ("nan", "inf"):
        doc[draw(st.sampled_from([k for k, v in base.items() if isinstance(v, float)]))] = (
            math.nan if kind == "nan" else -math.inf
        )
    elif kind == "negative_range":
        doc["range_m" if base is PLOT else "sigma_m"] = -draw(
            st.floats(min_value=1e-3, max_value=1e6)
        )
    elif kind == "bearing":
        if base is PLOT:
            doc["bearing_rad"] = draw(
                st.one_of(
                    st.floats(min_value=3.1416, max_value=1e3),
                    st.floats(min_value=-1e3, max_value=-3.14159266),
                )
            )
        else:
            doc["x_m"] = 1e9
    elif kind == "sigma":
        doc["sigma_range_m" if base is PLOT else "sigma_m"] = draw(
            st.floats(max_value=0.0, min_value=-10.0)
        )
    elif kind == "version":
        doc["schema_version"] = draw(st.integers().filter(lambda v: v != 1))
    elif kind == "oversized":
        doc["pad"] = "x" * 70_000
    elif kind == "future":
        doc["t_s"] = NOW + draw(st.floats(min_value=4000.0, max_value=1e9))
    elif kind == "past":
        doc["t_s"] = draw(st.floats(min_value=0.0, max_value=NOW - 4000.0))
    elif kind == "id":
        doc["sensor_id" if base is PLOT else "target_id"] = draw(
            st.sampled_from(["", "a/b", "*", "x" * 65, "ü"])
        )
    elif kind == "array":
        return key, json.dumps([doc]).encode()
    elif kind == "key":  # valid message on the wrong sensor's key
        return (KEYS.radar("R9") if base is PLOT else KEYS.gps("T9")), json.dumps(doc).encode()
    payload = json.dumps(doc, allow_nan=True).encode()
    if kind not in ("future", "past", "oversized"):
        assume(not valid(RadarPlot if base is PLOT else GpsFix, payload))  # truly bad only
    return key, payload


def valid(model: type[Message], payload: bytes) -> bool:
    try:
        codec.decode(model, payload)
    except codec.DecodeError:
        return False
    return True


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(st.integers(0, len(GOOD_ITEMS)), bad_payload()), min_size=25, max_size=25)
)
def test_bad_payloads_are_rejected_and_lose_nothing(bad):
    """400 examples x 25 bad payloads = 10,000, each at a random place in a good stream."""
    items = list(GOOD_ITEMS)
    for position, payload in sorted(bad, key=lambda b: -b[0]):
        items.insert(position, payload)
    corrected, node = run(items)
    assert [c.model_dump() for c in corrected] == [c.model_dump() for c in CLEAN]
    assert len(node.rejections) == len(bad)
    assert {r.reason for r in node.rejections} <= SPECIFIC
    assert node.counters["rejected"] == len(bad)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_decoders_refuse_anything_invalid_with_a_reason(payload):
    reasons = []
    for model in (RadarPlot, GpsFix, CorrectedPlot):
        try:
            codec.decode(model, payload)
        except codec.DecodeError as exc:
            reasons.append(exc.reason)
    assert set(reasons) <= SPECIFIC


# -- schema-valid but implausible messages: none is adopted, nothing good is lost ------------------
ATTACK_START = NOW - 40.0  # a live range: stamps near the wall clock
ATTACK_STREAM = attacks.good_stream(ATTACK_START, 36)
PART1 = [m for m in ATTACK_STREAM if m.t_s < ATTACK_START + 12]  # attacked
PART2 = [m for m in ATTACK_STREAM if ATTACK_START + 12 <= m.t_s < ATTACK_START + 24]  # after it
PART3 = [m for m in ATTACK_STREAM if m.t_s >= ATTACK_START + 24]  # into a restored service
LAG_S = 0.02


def attacked_service() -> tuple[CorrectionService, StandInNode]:
    svc = CorrectionService(attacks.settings(), BusSettings())
    node = StandInNode()
    svc._node = node  # type: ignore[assignment]
    return svc, node


def feed_through(svc: CorrectionService, items: list[tuple[str, bytes, bool]]) -> None:
    """Received live: a good message at its own time (+20 ms), an attack with the one before."""
    now = NOW
    for key, payload, good in items:
        if good:
            now = json.loads(payload)["t_s"] + LAG_S
        svc.take(Received(key, payload, codec.DEFAULT_ENCODING, now), now)
        svc.tick(now)


def good_plots(messages: list) -> dict[tuple[str, int, int, float], RadarPlot]:
    return {(m.sensor_id, m.scan, m.plot_id, m.t_s): m for m in messages if m.target_id == "T2"}


def answered(node: StandInNode) -> dict[tuple[str, int, int, float], CorrectedPlot]:
    return {
        (m.sensor_id, m.scan, m.plot_id, m.t_s): m
        for _, m in node.published
        if isinstance(m, CorrectedPlot)
    }


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(attacks.recipes(PART1), min_size=1, max_size=60))
def test_implausible_messages_are_refused_and_correction_resumes(recipes):
    """Any mix of implausible messages in the first 12 scans: every good plot is answered, none
    is rejected, from two scans after the attack all are `corrected`, and the snapshot taken
    then restores into a fresh service that corrects the rest at once."""
    svc, node = attacked_service()
    feed_through(svc, attacks.interleave(PART1, recipes, KEYS))
    feed_through(svc, attacks.interleave(PART2, [], KEYS))
    svc.tick(PART2[-1].t_s + 10.0)
    got = answered(node)
    good = good_plots(PART1 + PART2)
    assert set(good) <= set(got)  # none lost
    good_prefixes = {codec.prefix(codec.encode(m)) for m in PART1 + PART2}
    assert not [r for r in node.rejections if r.payload_prefix in good_prefixes]
    resumed = [got[k] for k in good if k[3] >= ATTACK_START + 14]
    assert {p.status for p in resumed} == {"corrected"}
    doc = json.loads(json.dumps(snapshot.export_state(svc.engine)))
    fresh, fresh_node = attacked_service()
    snapshot.import_state(fresh.engine, doc)
    feed_through(fresh, attacks.interleave(PART3, [], KEYS))
    fresh.tick(PART3[-1].t_s + 10.0)
    after = answered(fresh_node)
    assert fresh_node.rejections == []
    assert {after[k].status for k in good_plots(PART3)} == {"corrected"}
