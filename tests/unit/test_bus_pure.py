"""The bus's configuration, keys and inbox, without a network."""

import json
import threading
import time
from collections import Counter

import numpy as np
import pytest

from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import CorrectedPlot, TrackState
from errxfer.services.bus.inbox import Inbox, Received
from errxfer.services.bus.ratelimit import Bounded, Summary
from errxfer.services.bus.session import zenoh_config
from errxfer.services.bus.settings import BusSettings


def test_multicast_scouting_is_off_by_default_and_endpoints_are_explicit():
    conf = zenoh_config(BusSettings(mode="client", connect=["tcp/127.0.0.1:7999"]))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("mode")) == "client"


@pytest.mark.parametrize(
    ("text", "enabled"),
    [
        ('{ mode: "peer" }', False),
        ("{ scouting: { multicast: { enabled: true } } }", True),
        ("{ scouting: { multicast: { enabled: false } } }", False),
    ],
)
def test_only_a_config_file_can_turn_multicast_on(tmp_path, text, enabled):
    path = tmp_path / "z.json5"
    path.write_text("// a zenoh config\n" + text)
    conf = zenoh_config(BusSettings(zenoh_config=path))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is enabled


def test_settings_from_the_environment_and_bad_endpoints(monkeypatch):
    monkeypatch.setenv("ERRXFER_CONNECT", '["tcp/10.1.2.3:7447"]')
    monkeypatch.setenv("ERRXFER_ROOT", "range/a")
    s = BusSettings()
    assert (s.connect, s.root) == (["tcp/10.1.2.3:7447"], "range/a")
    with pytest.raises(ValueError, match="connect"):
        BusSettings(connect=["127.0.0.1:7447"])


def test_keys_build_and_parse():
    keys = Keys("range/a")
    assert keys.tracks("R1", "raw", "T2") == "range/a/tracks/R1/raw/T2"
    assert keys.schema("range/a/tracks/R1/raw/T2") is TrackState
    assert keys.schema("range/a/corrected/R1") is CorrectedPlot
    assert keys.parse("range/a/corrected/R1/extra") is None
    assert keys.parse("other/corrected/R1") is None
    parsed = keys.parse("range/a/alive/correction/x")
    assert parsed is not None
    assert parsed.kind == "alive"
    with pytest.raises(ValueError, match="root"):
        Keys("bad root/*")


def item(i: int, key: str = "k", t_recv: float = 0.0) -> Received:
    return Received(key=key, payload=str(i).encode(), encoding="", t_recv=t_recv)


def payloads(items: list[Received]) -> list[tuple[str, int]]:
    return [(it.key, int(it.payload)) for it in items]


def test_ring_inbox_drops_the_oldest_and_counts():
    inbox = Inbox(3, "ring")
    for i in range(5):
        inbox.put(item(i))
    assert inbox.dropped == 2
    got = [inbox.get(0) for _ in range(3)]
    assert [int(g.payload) if g else None for g in got] == [2, 3, 4]
    assert inbox.get(0.01) is None
    assert inbox.take_shed() == {"k": 2}
    assert inbox.take_shed() == {}


def test_inbox_takes_samples_in_the_order_they_arrived_across_keys():
    """A reference's GPS and its radar's plots stay in step under a backlog: one fix, then its
    scan's plots (each key within its rate)."""
    inbox = Inbox(1000, "shed", key_rate=20_000.0)
    arrived = []
    for scan in range(30):
        arrived.append(("gps", scan))
        arrived += [("radar", 10 * scan + i) for i in range(10)]
    for n, (key, i) in enumerate(arrived):
        inbox.put(item(i, key, t_recv=1e-3 * n))  # 1,000 samples/s in all
    assert payloads(inbox.get_many(1000, 0)) == arrived


def test_linger_holds_a_sample_only_until_it_has_waited_that_long_since_its_arrival():
    """`get_many(linger=...)` lets others join the oldest sample until it is `linger` old: one
    that arrived a minute ago is not held again for a 30 s linger (without that rule the take
    would sleep 30 s and miss the join's 10 s), and a later one is taken with it."""
    inbox = Inbox(100, "shed")
    now = time.time()
    inbox.put(item(0, t_recv=now - 60.0))
    inbox.put(item(1, t_recv=now - 40.0))
    got: list[list[Received]] = []
    taker = threading.Thread(target=lambda: got.append(inbox.get_many(10, 1.0, linger=30.0)))
    taker.start()
    taker.join(10.0)
    assert not taker.is_alive()
    assert [payloads(g) for g in got] == [[("k", 0), ("k", 1)]]


def test_a_key_above_its_rate_goes_after_the_others_arriving_meanwhile():
    """A flood of 1,000 samples in 10 ms on one key, 1,000/s allowed: its samples are stamped
    1 ms apart, into the future, so the other key's three, arriving among it at 1, 5 and 9 ms,
    go before the flood's samples after those times (not after the whole flood)."""
    inbox = Inbox(10_000, "shed", key_rate=1_000.0)
    for i in range(1000):
        inbox.put(item(i, "flood", t_recv=1e-5 * i))
        if i in (100, 500, 900):
            inbox.put(item(i, "good", t_recv=1e-5 * i))
    got = payloads(inbox.get_many(10_000, 0))
    assert [n for n, (k, _) in enumerate(got) if k == "good"] == [2, 7, 12]
    assert [i for k, i in got if k == "flood"] == list(range(1000))  # in its own order


def big(i: int, size: int, key: str, t_recv: float = 0.0) -> Received:
    """A sample of `size` bytes whose payload starts with its number."""
    return Received(key=key, payload=f"{i} ".encode().ljust(size, b"."), encoding="", t_recv=t_recv)


@pytest.mark.parametrize("policy", ["shed", "ring"])
def test_a_key_of_large_samples_sheds_its_own_bytes_never_another_keys_sample(policy):
    """The inbox's byte budget: a feed putting 1 MB samples far below the sample count's bound
    holds at most `max_bytes` over all keys, gives up its own samples (counted), and a key of
    small samples within its share loses none. Expected from the budget's arithmetic: 10 MB
    hold the good key's 20 kB and 9 of the flood's 1 MB samples."""
    inbox = Inbox(100_000, policy, max_bytes=10 * 2**20)
    for i in range(200):
        inbox.put(big(i, 2**20, "flood"))
        if i % 10 == 0:
            inbox.put(big(i, 1000, "good"))
        held = sum(len(x.payload) for q in inbox._queues.values() for _, _, x in q)
        assert held <= inbox.max_bytes
    assert inbox.take_shed() == {"flood": 200 - 9}
    got = inbox.get_many(1000, 0)
    good = [int(x.payload.split()[0]) for x in got if x.key == "good"]
    flood = [int(x.payload.split()[0]) for x in got if x.key == "flood"]
    assert good == list(range(0, 200, 10))
    assert flood == (list(range(9)) if policy == "shed" else list(range(191, 200)))
    inbox.put(big(0, 9 * 2**20, "alone"))  # all bytes given back: a large one fits again
    assert inbox.take_shed() == {} and len(inbox) == 1


def test_a_key_of_large_samples_goes_after_the_small_ones_arriving_meanwhile():
    """Samples are spaced by their bytes too (`key_byte_rate`): 1 MB samples at 100 MB/s are
    10 ms apart, so the small sample that arrives 15 ms into a burst of ten (all in 1 ms) goes
    before the burst's samples stamped after it (the 3rd on), not after the whole burst."""
    inbox = Inbox(1000, "shed", key_byte_rate=100e6)
    for i in range(10):
        inbox.put(big(i, 10**6, "scans", t_recv=1e-4 * i))
    inbox.put(big(0, 100, "plots", t_recv=0.015))
    got = [x.key for x in inbox.get_many(1000, 0)]
    assert got.index("plots") == 2


def test_a_flooding_key_sheds_its_own_newest_never_another_keys_sample():
    inbox = Inbox(10, "shed")
    for i in range(100):
        inbox.put(item(i, "flood"))  # never waits
        if i % 20 == 0:
            inbox.put(item(i, "good"))
    assert len(inbox) == 10
    assert inbox.take_shed() == {"flood": 100 - 5}  # 5 good ones kept: the flood holds 5
    got = payloads(inbox.get_many(10, 0))
    assert [i for k, i in got if k == "good"] == [0, 20, 40, 60, 80]
    assert [i for k, i in got if k == "flood"] == [0, 1, 2, 3, 4]  # its stream up to overload
    assert inbox.dropped == 95


def test_bounded_lets_a_burst_through_per_window_and_summarises_the_rest():
    bounded: Bounded[str, int] = Bounded(3, 1.0, "other")
    allowed = [bounded.allow("invalid_json", 0.01 * i, i) for i in range(10)]
    assert allowed == [True] * 3 + [False] * 7
    assert bounded.allow("schema", 0.2, 0)  # each key its own window
    assert bounded.closed(0.5) == []
    assert bounded.closed(1.0) == [Summary("invalid_json", 7, 9)]
    assert bounded.closed(1.3) == []  # "schema" had nothing held back: forgotten silently
    assert bounded.allow("invalid_json", 1.5, 10)  # a new window


@pytest.mark.parametrize(("capacity", "most_takes", "puts"), [(7, 3, 0.6), (30, 20, 0.93)])
@pytest.mark.parametrize("policy", ["shed", "ring"])
def test_inbox_agrees_with_a_plain_model_of_fair_queues(policy, capacity, most_takes, puts):
    """Seeded random puts and takes over five keys against a plain model: per-key lists of
    virtual stamps (the arrival time, or the key's last stamp + 1/rate when it sends faster),
    the oldest stamp taken first, and when full, one of the longest keys (the new sample's, if
    it is one) gives up its newest (`shed`) or oldest (`ring`). Takes of up to `most_takes`
    (a key's samples taken in a row while its first is the oldest), `puts` of the steps puts."""
    rng = np.random.default_rng(11)
    rate = 200.0  # k0 floods at ~180/s of 1,000 samples/s: its stamps run ahead
    inbox = Inbox(capacity, policy, key_rate=rate)
    queues: dict[str, list[tuple[float, int]]] = {}
    stamps: dict[str, float] = {}
    shed: Counter[str] = Counter()
    for i in range(3000):
        if rng.random() < puts:
            key = f"k{int(rng.integers(5)) if rng.random() < 0.5 else 0}"  # k0 floods
            t = 1e-3 * i
            inbox.put(item(i, key, t_recv=t))
            stamps[key] = t if key not in stamps else max(t, stamps[key] + 1 / rate)
            queues.setdefault(key, []).append((stamps[key], i))
            given_up = inbox.take_shed()
            if sum(map(len, queues.values())) > capacity:
                most = max(map(len, queues.values()))
                longest = {k for k in queues if len(queues[k]) == most}
                [(victim, n)] = given_up.items()
                assert n == 1 and victim in longest and (victim == key or key not in longest)
                queues[victim].pop(-1 if policy == "shed" else 0)
                shed[victim] += 1
                if not queues[victim]:
                    del queues[victim]
        else:
            most = int(rng.integers(1, most_takes + 1))
            want: list[tuple[str, int]] = []
            while len(want) < most and queues:
                key = min(queues, key=lambda k: queues[k][0])
                _, n = queues[key].pop(0)
                want.append((key, n))
                if not queues[key]:
                    del queues[key]
                    if stamps[key] < 1e-3 * n:  # caught up with the clock: forgotten
                        del stamps[key]
            got = payloads(inbox.get_many(most, 0))
            assert got == want
        assert len(inbox) == sum(map(len, queues.values()))
    assert sum(shed.values()) == inbox.dropped > 0
    assert shed.most_common(1)[0][0] == "k0"  # the key that floods pays most


@pytest.mark.parametrize("policy", ["shed", "ring"])
def test_samples_put_at_once_are_queued_and_shed_as_if_put_one_by_one(policy):
    """A drain moves what zenoh's channel holds in one `put_many`: seeded runs of samples over
    three keys (k0 flooding), each run put at once in one inbox and one by one in another,
    leave the two alike: the same samples shed per key, the same taken in the same order."""
    rng = np.random.default_rng(5)
    one, many = Inbox(20, policy, key_rate=200.0), Inbox(20, policy, key_rate=200.0)
    n = 0
    for _ in range(300):
        size = int(rng.integers(1, 12))
        run = [
            item(n + j, f"k{int(rng.integers(3)) if rng.random() < 0.5 else 0}", 1e-3 * (n + j))
            for j in range(size)
        ]
        n += size
        for sample in run:
            one.put(sample)
        many.put_many(run)
        assert one.take_shed() == many.take_shed()
        most = int(rng.integers(1, 8))
        assert payloads(one.get_many(most, 0)) == payloads(many.get_many(most, 0))
        assert len(one) == len(many)
    assert one.dropped == many.dropped > 0


def test_latencies_observed_at_once_count_as_observed_one_by_one():
    """`Metrics.observe_latency`: each bucket's count and the sum as `observe` of each gives
    (values on the bounds, past the last, negative), the sum to rounding; a few at once and
    many."""
    from prometheus_client import generate_latest

    from errxfer.services.bus.metrics import LATENCY_BUCKETS_S, Metrics

    rng = np.random.default_rng(5)
    values = np.concatenate([LATENCY_BUCKETS_S, [7.0, -1.0], rng.exponential(0.01, 500)])
    one, many = Metrics(dict, lambda: 0), Metrics(dict, lambda: 0)
    for v in values.tolist():
        one.latency.observe(v)
    many.observe_latency(values[:20].tolist())  # a few (bisected), then many (one search)
    many.observe_latency(values[20:].tolist())

    def page(metrics: Metrics) -> dict[str, float]:
        lines = generate_latest(metrics.registry).decode().splitlines()
        pairs = (line.rsplit(" ", 1) for line in lines if line.startswith("errxfer_latency"))
        return {k: float(v) for k, v in pairs if "created" not in k}

    a, b = page(one), page(many)
    assert a.keys() == b.keys() and len(a) == len(LATENCY_BUCKETS_S) + 3
    assert {k: v for k, v in a.items() if "sum" not in k} == {
        k: v for k, v in b.items() if "sum" not in k
    }
    assert b["errxfer_latency_seconds_sum"] == pytest.approx(a["errxfer_latency_seconds_sum"])
