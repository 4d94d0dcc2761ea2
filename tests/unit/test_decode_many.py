"""Plots that come one per message, taken a pass's run at a time (`codec.decode_many`,
`Service.take_rows`): each payload decodes, or is refused with its reason and detail, exactly as
it is alone (`codec.decode`), over seeded corruptions among good payloads; no payload reaches
into its neighbour's; and a pass that takes a run of samples together rejects and corrects what
taking them one at a time does."""

from __future__ import annotations

import json
import random
from collections import Counter

import pytest

from errxfer.schemas import codec
from errxfer.schemas.codec import DecodeError
from errxfer.schemas.messages import CorrectedPlot, RadarPlot
from errxfer.services.bus.inbox import Received
from tests.unit.test_fuzz import CLEAN, GOOD_ITEMS, NOW, StandInNode, service

PLOTS = [p for k, p in GOOD_ITEMS if "/radar/" in k]
ENCODINGS = [None, codec.DEFAULT_ENCODING, "application/json", codec.encoding(RadarPlot)]
EDITS = [  # (what a faulty feed or an attacker changes in a plot's JSON)
    (b'"plot_id":', b'"plot_id":1.0,"x":'),
    (b'"scan":', b'"scan":"7","y":'),
    (b'"sigma_range_m":', b'"sigma_range_m":-1,"z":'),
    (b'"range_m":', b'"range_m":1e999,"w":'),
    (b'"elevation_rad":null', b'"elevation_rad":0.1'),
    (b'"schema_version":1', b'"schema_version":2'),
    (b'"target_id":', b'"target_id":"a b","v":'),
    (b'"sensor_id":', b'"sensor_id":null,"u":'),
]


def corrupted(seed: int, count: int) -> tuple[list[bytes], list[str | None]]:
    """Good plots, a third of them corrupted: a field's value edited, bytes cut, replaced or
    added, two documents in one, a payload too large, or a wrong encoding."""
    rnd = random.Random(seed)
    payloads, encodings = [], []
    for _ in range(count):
        p, enc = rnd.choice(PLOTS), rnd.choice(ENCODINGS)
        u = rnd.random()
        if u < 0.12:
            old, new = rnd.choice(EDITS)
            p = p.replace(old, new, 1)
        elif u < 0.2:
            b = bytearray(p)
            for _ in range(rnd.randint(1, 3)):
                b[rnd.randrange(len(b))] = rnd.randrange(256)
            p = bytes(b)
        elif u < 0.25:
            p = p[: rnd.randrange(len(p))]
        elif u < 0.28:
            p = p + b"," + p
        elif u < 0.3:
            p = p[:-1] + b" " * codec.MAX_PAYLOAD_BYTES + b"}"
        elif u < 0.33:
            enc = "text/plain"
        payloads.append(p)
        encodings.append(enc)
    return payloads, encodings


def alone(payload: bytes, encoding: str | None) -> RadarPlot | tuple[str, str]:
    try:
        return codec.decode(RadarPlot, payload, encoding)
    except DecodeError as exc:
        return exc.reason, exc.detail


@pytest.mark.parametrize("seed", range(6))
def test_each_payload_decodes_or_is_refused_as_it_is_alone(seed):
    payloads, encodings = corrupted(seed, 300)
    messages, failed = codec.decode_many(RadarPlot, payloads, encodings)
    got: list[RadarPlot | tuple[str, str]] = list(messages)
    for i, exc in failed:
        got.insert(i, (exc.reason, exc.detail))
    want = [alone(p, e) for p, e in zip(payloads, encodings, strict=True)]
    assert got == want
    assert 50 < len(failed) < 150  # (both kinds there)


def test_a_payload_never_reaches_into_its_neighbours():
    """Halves of plots, each no document alone, that joined in an array would be two plots;
    and two plots in one payload: each refused alone, the plot between them taken."""
    a, b = PLOTS[0], PLOTS[1]
    cut = a.index(b'"range_m"')
    payloads = [a[:cut] + b'"x":"', b'","' + a[cut + 1 :], b, a + b"," + b]
    messages, failed = codec.decode_many(RadarPlot, payloads, [None] * 4)
    assert [(i, exc.reason) for i, exc in failed] == [
        (0, "invalid_json"),
        (1, "invalid_json"),
        (3, "invalid_json"),
    ]
    assert messages == [codec.decode(RadarPlot, b)]


class PassNode(StandInNode):
    def flush(self) -> None:
        pass


@pytest.mark.parametrize("per_pass", [5, 64, 256])
def test_a_pass_rejects_and_corrects_what_one_sample_at_a_time_does(per_pass):
    """The good stream with bad plots among its plots (and a plot of R2 on R1's key), taken
    `per_pass` samples a pass: each bad sample rejected alone with the reason and detail it
    has when taken alone, and the good plots corrected as without the bad (CLEAN)."""
    rnd = random.Random(per_pass)
    items: list[tuple[str, bytes]] = []
    inserted = 0
    for key, payload in GOOD_ITEMS:
        items.append((key, payload))
        if "/radar/" in key and rnd.random() < 0.4:
            doc = json.loads(payload)
            bad = [
                payload[:-3],
                json.dumps(doc | {"range_m": -5.0}).encode(),
                json.dumps(doc | {"extra": 1}).encode(),
                json.dumps(
                    doc | {"sensor_id": "R2" if doc["sensor_id"] != "R2" else "R1"}
                ).encode(),
            ]
            items.append((key, rnd.choice(bad)))
            inserted += 1
    svc, _ = service()
    node = PassNode()
    svc._node = node  # type: ignore[assignment]
    received = [
        Received(k, p, codec.DEFAULT_ENCODING, NOW + i * 1e-4) for i, (k, p) in enumerate(items)
    ]
    for i in range(0, len(received), per_pass):
        svc.serve(received[i : i + per_pass])
    svc.tick(NOW + 1e6)
    corrected = [m for _, m in node.published if isinstance(m, CorrectedPlot)]
    assert corrected == CLEAN

    one, one_node = service()
    for item in received:
        one.take(item, item.t_recv)
        one.tick(item.t_recv)
    one.tick(NOW + 1e6)

    def said(n: StandInNode) -> Counter[tuple[str, str, str, str]]:
        return Counter((r.key, r.reason, r.detail, r.payload_prefix) for r in n.rejections)

    assert said(node) == said(one_node)
    assert sum(said(node).values()) == inserted >= 3
    assert node.counters["rejected.internal_error"] == 0
