"""The bus's configuration, keys and inbox, without a network."""

import json
import threading

import pytest

from schemas.keys import Keys
from schemas.messages import CorrectedPlot, TrackState
from services.bus.inbox import Inbox, Received
from services.bus.session import zenoh_config
from services.bus.settings import BusSettings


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


def item(i: int) -> Received:
    return Received(key=f"k/{i}", payload=b"", encoding="", t_recv=0.0)


def test_ring_inbox_drops_the_oldest_and_counts():
    inbox = Inbox(3, "ring")
    for i in range(5):
        inbox.put(item(i))
    assert inbox.dropped == 2
    got = [inbox.get(0) for _ in range(3)]
    assert [g.key if g else None for g in got] == ["k/2", "k/3", "k/4"]
    assert inbox.get(0.01) is None


def test_block_inbox_loses_nothing_and_waits_for_room():
    inbox = Inbox(2, "block")
    done = threading.Event()

    def produce():
        for i in range(6):
            inbox.put(item(i))
        done.set()

    threading.Thread(target=produce).start()
    got: list[str] = []
    while len(got) < 6:
        it = inbox.get(5.0)
        assert it is not None
        got.append(it.key)
    assert done.wait(5.0)
    assert got == [f"k/{i}" for i in range(6)]
    assert inbox.dropped == 0
