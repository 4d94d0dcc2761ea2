"""The router's security from deploy/, shown from the receiving side.

A Python router loads the shipped deploy/zenoh/router.json5 (generated from
deploy/deployment.toml by `errxfer deploy-config`) itself, with only its listen endpoint (a free
127.0.0.1 port) and its files' paths written over it: the credentials that deploy-config
generates into a temporary directory, and the certificates deploy/tls/make-certs.sh makes there.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import json5
import pytest
import zenoh

from errxfer.schemas import Scenario, codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import CorrectedPlot, GpsFix, RadarPlot
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.session import open_session
from errxfer.services.bus.settings import BusError, BusSettings, InsecureBus
from errxfer.services.demo import free_endpoint
from errxfer.services.deploy import files
from errxfer.services.deploy.plan import Deployment, router_json5
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import key_of
from tests.integration.conftest import TIMEOUT_S, Observer, running, wait_listening

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
ROUTER = DEPLOY / "zenoh" / "router.json5"
DEPLOYMENT = DEPLOY / "deployment.toml"
KEYS = Keys()


@dataclass(frozen=True)
class Deployed:
    """A deployment's generated secrets (and certificates) in a temporary directory."""

    router: Path  # the router config the router loads
    out: Path
    certs: Path | None = None

    @property
    def credentials(self) -> Path:
        return self.out / "secrets" / "credentials.txt"

    @property
    def passwords(self) -> dict[str, str]:
        return files.read_credentials(self.credentials)

    def router_overrides(self, endpoint: str) -> dict[str, object]:
        """The router's listen endpoint and its files' paths: all that a test rewrites."""
        out: dict[str, object] = {
            "listen/endpoints": [endpoint],
            "transport/auth/usrpwd/dictionary_file": str(self.credentials),
        }
        if self.certs is not None:
            tls = json5.loads(self.router.read_text())["transport"]["link"]["tls"]
            for key, value in tls.items():
                if isinstance(value, str):
                    out[f"transport/link/tls/{key}"] = str(self.certs / "router" / Path(value).name)
        return out


def deploy(out: Path, deployment: Path | Deployment = DEPLOYMENT, certs: Path | None = None):
    """Generate a deployment's secrets into `out`: the shipped one, or another (whose router
    config is then generated there too)."""
    if isinstance(deployment, Path):
        files.write(files.load(deployment), str(deployment), out)
        return Deployed(ROUTER, out, certs)
    files.write(deployment, "test", out)
    return Deployed(out / "zenoh" / "router.json5", out, certs)


@pytest.fixture(scope="module")
def deployed(tmp_path_factory) -> Deployed:
    return deploy(tmp_path_factory.mktemp("deploy"))


def router_settings(deployed: Deployed, endpoint: str, **overrides: object) -> BusSettings:
    return BusSettings(
        mode="router",
        zenoh_config=deployed.router,
        zenoh_overrides={**deployed.router_overrides(endpoint), **overrides},
    )


def client(
    deployed: Deployed, endpoint: str, user: str | None, password: str | None = None, **tls: Path
) -> BusSettings:
    pw = deployed.passwords.get(user or "") if password is None else password
    if deployed.certs is not None and "tls_root_ca" not in tls:
        tls["tls_root_ca"] = deployed.certs / "ca.pem"
    return BusSettings(
        mode="client",
        connect=[endpoint],
        user=user,
        password=pw,
        connect_timeout_s=2.0,
        **tls,  # type: ignore[arg-type]
    )


@dataclass(frozen=True)
class Bus:
    """A running router of a deployment."""

    deployed: Deployed
    endpoint: str

    def client(self, user: str | None, password: str | None = None, **tls: Path) -> BusSettings:
        return client(self.deployed, self.endpoint, user, password, **tls)


@pytest.fixture(scope="module")
def secured(deployed) -> Iterator[Bus]:
    endpoint = free_endpoint()
    with Node(router_settings(deployed, endpoint), "router", "secured"):
        yield Bus(deployed, endpoint)


class Catch:
    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.event = threading.Event()
        self.sub_events: list[tuple[bytes, threading.Event]] = []
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        payload = s.payload.to_bytes()
        self.got.append((str(s.key_expr), payload))
        self.event.set()
        for wanted, event in list(self.sub_events):
            if payload == wanted:
                event.set()

    def keys(self) -> list[str]:
        return [k for k, _ in self.got]


def put_and_check(bus: Bus, writer: str, key: str, marker: bytes) -> bool:
    """Does a put by `writer` on `key` reach a subscribed reader?

    First the reader's subscription is shown to work end to end (puts of correction-a on its
    own corrected/R1, until one arrives). Then the writer puts; a delivered put is waited for,
    and an absent one is judged after a later put of the correction has arrived, plus a
    margin."""
    fence_key = KEYS.corrected("R1")
    with open_session(bus.client("remote")) as reader_session:
        catch = Catch(reader_session, f"{KEYS.root}/**")
        with (
            Node(bus.client("correction-a"), "probe") as ok,
            Node(bus.client(writer), "w") as w,
        ):
            for _ in range(100):
                ok.session.put(fence_key, b"ready")
                if catch.event.wait(0.1):
                    break
            assert catch.got, "the reader's subscription never worked"

            def seen(payload: bytes) -> threading.Event:
                event = threading.Event()
                catch.sub_events.append((payload, event))
                return event

            arrived = seen(marker)
            publisher = w.session.declare_publisher(key)  # as the services put: declared publishers
            publisher.put(marker)
            if arrived.wait(2.0):
                return True
            fence = seen(b"fence")
            ok.session.put(fence_key, b"fence")
            assert fence.wait(5.0)
            return arrived.wait(0.5)


# who may write what ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("writer", "key", "allowed"),
    [
        ("radar-R1", "radar/R1", True),
        ("radar-R1", "radar_scan/R1", True),
        ("radar-R1", "radar/R2", False),
        ("radar-R1", "gps/T1", False),
        ("radar-R1", "corrected/R1", False),
        ("gps-T1", "gps/T1", True),
        ("gps-T1", "gps/T2", False),
        ("gps-T1", "radar/R1", False),
        ("correction-a", "corrected/R1", True),
        ("correction-a", "corrected/R2", False),  # b's sensor
        ("correction-b", "corrected/R2", True),
        ("tracker", "corrected/R1", False),
        ("simulator", "corrected/R1", False),
        ("viewer", "corrected/R1", False),
        ("remote", "corrected/R1", False),
        ("remote", "radar/R1", False),
        ("tracker", "tracks/R1/corrected/T2", True),
        ("correction-a", "missed/correction", True),  # its losses, announced
        ("tracker", "missed/tracker", True),
        ("tracker", "missed/correction", False),
        ("radar-R1", "missed/correction", False),
    ],
)
def test_each_identity_writes_only_its_own_keys(secured, writer, key, allowed):
    marker = f"{writer} on {key}".encode()
    assert put_and_check(secured, writer, f"{KEYS.root}/{key}", marker) is allowed


@pytest.fixture(scope="module")
def thirty(tmp_path_factory) -> Iterator[Bus]:
    """A generated deployment of 30 radars, 5 references and 3 correction instances."""
    sensors = [f"R{i}" for i in range(1, 31)]
    deployment = Deployment(
        sensors=sensors,
        references=[f"T{i}" for i in range(1, 6)],
        corrections={"a": sensors[:10], "b": sensors[10:20], "c": sensors[20:]},
        readers=["remote"],
    )
    deployed = deploy(tmp_path_factory.mktemp("thirty"), deployment)
    endpoint = free_endpoint()
    with Node(router_settings(deployed, endpoint), "router", "thirty"):
        yield Bus(deployed, endpoint)


@pytest.mark.parametrize(
    ("writer", "key", "allowed"),
    [
        ("radar-R17", "radar/R17", True),
        ("radar-R17", "radar/R7", False),
        ("radar-R17", "radar/R1", False),  # a prefix of R17's own name
        ("radar-R1", "radar/R17", False),
        ("radar-R30", "radar_scan/R30", True),
        ("gps-T4", "gps/T4", True),
        ("gps-T4", "gps/T5", False),
        ("correction-b", "corrected/R11", True),
        ("correction-b", "corrected/R21", False),
        ("correction-c", "corrected_scan/R30", True),
    ],
)
def test_a_generated_thirty_radar_deployment_confines_every_feed(thirty, writer, key, allowed):
    marker = f"{writer} on {key}".encode()
    assert put_and_check(thirty, writer, f"{KEYS.root}/{key}", marker) is allowed


def test_the_shipped_router_config_is_the_generated_one():
    """deploy/zenoh/router.json5 is what `errxfer deploy-config deploy/deployment.toml` writes."""
    expected = router_json5(files.load(DEPLOYMENT), "deploy/deployment.toml")
    assert ROUTER.read_text() == expected


# liveliness -------------------------------------------------------------------------------------
@pytest.mark.parametrize("faker", ["tracker", "viewer", "simulator", "remote", "radar-R1"])
def test_liveliness_cannot_be_faked(secured, faker):
    """A correction instance's token is seen by a reader; the same token declared by another
    identity is not."""
    with (
        Node(secured.client("remote"), "reader") as reader,
        Node(secured.client("correction-a"), "correction", "a") as genuine,
    ):
        genuine.declare_alive()
        assert reader.wait_alive(KEYS.alive("correction", "a"), 1, TIMEOUT_S)
        with Node(secured.client(faker), "correction", "x") as fake:
            fake.declare_alive()
            fake.token(KEYS.alive("correction", "b"))
            fake.token(KEYS.alive("sensor", "R2"))
            # A token let through would arrive within milliseconds: a second of margin.
            assert not reader.wait_alive(KEYS.alive("correction"), 2, 1.0)
            genuine.token(KEYS.alive("sensor", "R1"))
            assert reader.wait_alive(KEYS.alive("sensor", "R1"), 1, TIMEOUT_S)
            assert reader.alive(KEYS.alive("correction")) == ["errxfer/alive/correction/a"]
            assert reader.alive(KEYS.alive("sensor")) == ["errxfer/alive/sensor/R1"]


def test_only_the_owning_correction_answers_state_queries(secured):
    from errxfer.schemas.messages import BiasState

    state = BiasState(
        sensor_id="R1",
        calibrator="cumulative",
        range_m=1.0,
        bearing_rad=0.0,
        variance_range_m2=1.0,
        variance_bearing_rad2=1e-8,
        samples=3,
    )
    with (
        Node(secured.client("correction-a"), "correction") as corr,
        Node(secured.client("correction-b"), "correction") as other,
        Node(secured.client("tracker"), "t") as trk,
    ):
        corr.answer(KEYS.state(), lambda: {KEYS.state("R1"): state})
        other.answer(KEYS.state(), lambda: {KEYS.state("R1"): state, KEYS.state("R5"): state})
        trk.answer(KEYS.state(), lambda: {KEYS.state("R9"): state})
        with Node(secured.client("remote"), "remote") as remote:
            keys: list[str] = []
            for _ in range(20):
                keys = [k for k, _ in remote.query_now(f"{KEYS.root}/state/**", timeout_s=0.5)]
                if keys:
                    break
            assert keys == ["errxfer/state/R1"]  # once: b's forgery of R1 and R5 is denied


@pytest.mark.parametrize(
    ("user", "password"), [("radar-R1", "wrong"), ("nobody", "x"), (None, None)]
)
def test_a_wrong_or_missing_password_cannot_open_a_session(secured, user, password):
    with pytest.raises(BusError):
        open_session(secured.client(user, password or ""))


# example credentials ----------------------------------------------------------------------------
def test_nothing_shipped_holds_a_password():
    shipped = [REPO / "docker-compose.yml"] + [
        p for p in DEPLOY.rglob("*") if p.is_file() and "secrets" not in p.parts
    ]
    for path in shipped:
        text = path.read_text(errors="replace")
        assert "ERRXFER_PASSWORD=" not in text, path
        assert not re.search(r"\w-example-password", text), path  # a password, not the rule
        assert "PRIVATE KEY" not in text, path
    assert not (DEPLOY / "zenoh" / "credentials.txt").exists()


def test_a_service_refuses_an_example_password_unless_told_it_is_a_test(secured):
    settings = secured.client("radar-R1", "radar-example-password")
    with pytest.raises(InsecureBus, match="example password"):
        open_session(settings)
    allowed = settings.model_copy(update={"allow_example_credentials": True})
    with pytest.raises(BusError):  # allowed to try; the router does not know it
        open_session(allowed)


def test_the_router_refuses_a_credentials_file_with_an_example_password(tmp_path, deployed):
    example = tmp_path / "credentials.txt"
    example.write_text("radar-R1:sensor-example-password\nremote:Zq9x7Q2p\n")
    endpoint = free_endpoint()
    settings = router_settings(
        deployed, endpoint, **{"transport/auth/usrpwd/dictionary_file": str(example)}
    )
    with pytest.raises(InsecureBus, match="example password"):
        open_session(settings)
    done = subprocess.run(
        [sys.executable, "-m", "errxfer", "router", "--zenoh-config", str(ROUTER)]
        + ["--zenoh-overrides", str(_overrides_file(tmp_path, deployed, endpoint, example))],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=_env(),
    )
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("errxfer: refusing to start:") and "example password" in line
    allowed = settings.model_copy(update={"allow_example_credentials": True})
    with (
        Node(allowed, "router", "test"),
        open_session(client(deployed, endpoint, "remote", "Zq9x7Q2p")) as s,
    ):
        assert s.info.routers_zid()


def test_plain_tcp_beyond_loopback_is_refused_unless_allowed(tmp_path):
    bare = tmp_path / "bare.json5"
    bare.write_text('{mode: "router"}')
    with pytest.raises(InsecureBus, match="plain endpoint"):
        open_session(BusSettings(connect=["tcp/192.0.2.1:7447"]))
    with pytest.raises(InsecureBus, match="plain endpoint"):
        open_session(BusSettings(mode="router", listen=["tcp/0.0.0.0:7447"], connect=[]))
    with pytest.raises(InsecureBus, match="plain endpoint"):  # zenoh's own default: [::]
        open_session(BusSettings(mode="router", zenoh_config=bare))
    # Allowed, the session opens (and waits for nobody).
    allowed = BusSettings(connect=["tcp/192.0.2.1:7447"], connect_timeout_s=0, allow_plain_tcp=True)
    with pytest.raises(BusError):
        open_session(allowed)


# recovery under the shipped ACL ------------------------------------------------------------------
ERRXFER = [sys.executable, "-m", "errxfer"]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
    return env | extra


def _overrides_file(tmp: Path, deployed: Deployed, endpoint: str, credentials: Path | None = None):
    path = tmp / f"overrides-{endpoint.rsplit(':', 1)[1]}.json5"
    overrides = deployed.router_overrides(endpoint)
    if credentials is not None:
        overrides["transport/auth/usrpwd/dictionary_file"] = str(credentials)
    path.write_text(json.dumps(overrides))
    return path


def spawn_router(tmp: Path, deployed: Deployed, endpoint: str) -> subprocess.Popen[str]:
    """The router of the shipped config in a process of its own, once it listens."""
    proc = subprocess.Popen(
        [*ERRXFER, "router", "--zenoh-config", str(deployed.router)]
        + ["--zenoh-overrides", str(_overrides_file(tmp, deployed, endpoint))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    wait_listening(endpoint)
    return proc


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Feeds:
    """The feeds of a scenario, each under its own identity (radar-{id}, gps-{id})."""

    def __init__(self, bus: Bus, messages: list[RadarPlot | GpsFix]) -> None:
        self.messages = messages
        names = sorted(
            {
                f"radar-{m.sensor_id}" if isinstance(m, RadarPlot) else f"gps-{m.target_id}"
                for m in messages
            }
        )
        self.nodes = {name: Node(bus.client(name), "feed", name) for name in names}

    def __enter__(self) -> Feeds:
        for node in self.nodes.values():
            node.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        for node in self.nodes.values():
            node.close()

    def publish(self, m: RadarPlot | GpsFix) -> None:
        name = f"radar-{m.sensor_id}" if isinstance(m, RadarPlot) else f"gps-{m.target_id}"
        self.nodes[name].publish(key_of(KEYS, m), m)


def _scans(samples: list[Received]) -> set[int]:
    """The scans of the corrected plots received."""
    return {codec.decode(CorrectedPlot, s.payload).scan for s in samples}


def _messages(steps: int, seed: int) -> list[RadarPlot | GpsFix]:
    scenario = Scenario.model_validate({"steps": steps})
    return [m for m in feed(scenario, seed) if isinstance(m, RadarPlot | GpsFix)]


def test_a_router_restart_under_the_shipped_acl_loses_no_plot(tmp_path, deployed):
    """The router (the shipped config) is killed mid-stream and restarted on its port 1.5 s later
    while R1's and T1's feeds publish under their own identities: recovery brings back every plot
    published in the outage, and every one is corrected once."""
    from errxfer.services.correction.service import CorrectionService
    from errxfer.services.correction.settings import CorrectionSettings

    scenario = Scenario.model_validate({"steps": 60})
    messages = _messages(60, 4)
    endpoint = free_endpoint()
    bus = Bus(deployed, endpoint)
    router = spawn_router(tmp_path, deployed, endpoint)
    correction = CorrectionService(
        CorrectionSettings.from_scenario(scenario), bus.client("correction-a"), instance="a"
    )
    try:
        with (
            Feeds(bus, messages) as feeds,
            Node(bus.client("remote"), "observer") as watcher,
            running(correction),
        ):
            watch = Observer(watcher, KEYS.corrected("**"))
            radar = feeds.nodes["radar-R1"]
            assert radar.wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
            assert watcher.wait_alive(KEYS.alive("correction", "a"), 1, TIMEOUT_S)
            third = len(messages) // 3
            for i, m in enumerate(messages):
                if i == third:
                    router.kill()
                    router.wait(10)
                    restart_at = time.monotonic() + 1.5
                if i == 2 * third:
                    time.sleep(max(0.0, restart_at - time.monotonic()))  # the outage lasts 1.5 s
                    router = spawn_router(tmp_path, deployed, endpoint)
                feeds.publish(m)
                time.sleep(0.002)
            assert watch.wait_for(lambda s: len(s) >= 60), len(watch.samples)
            got = watch.messages(KEYS.corrected(""), KEYS)
        assert sorted(p.scan for p in got) == list(range(60))  # every plot, once
        assert correction.counters["missed"] == 0
    finally:
        stop(router)


def test_a_correction_killed_with_sigkill_catches_up_under_the_shipped_acl(tmp_path, deployed):
    """`errxfer correct` (identity correction-a, --state-dir) is killed with SIGKILL while the
    feeds go on; restarted, it fetches what it missed from the feeds' caches (history): every
    plot is corrected, none lost."""
    messages = _messages(40, 2)
    endpoint = free_endpoint()
    bus = Bus(deployed, endpoint)
    router = spawn_router(tmp_path, deployed, endpoint)
    args = [*ERRXFER, "correct", "--connect", endpoint, "--user", "correction-a"]
    args += ["--reference", "T1", "--rho", "0.9", "--instance", "a", "--state-dir", str(tmp_path)]
    args += ["--max-clock-skew", "off"]  # a prepared stream, stamped from 0
    env = _env(ERRXFER_PASSWORD=deployed.passwords["correction-a"])
    procs = []
    try:
        with Feeds(bus, messages) as feeds, Node(bus.client("remote"), "observer") as watcher:
            watch = Observer(watcher, KEYS.corrected("**"))
            restart_at = 0.0
            for step, part in enumerate((messages[:15], messages[15:45], messages[45:])):
                if step == 2:
                    time.sleep(max(0.0, restart_at - time.monotonic()))  # down for 1.5 s
                if step != 1:
                    procs.append(
                        subprocess.Popen(args, env=env, stderr=subprocess.DEVNULL, text=True)
                    )
                    assert watcher.wait_alive(KEYS.alive("correction", "a"), 1, TIMEOUT_S)
                    assert feeds.nodes["radar-R1"].wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
                for m in part:
                    feeds.publish(m)
                if step == 0:
                    assert watch.wait_for(lambda s: len(s) >= 2)  # scans 0 and 1
                    procs[0].kill()  # SIGKILL: no shutdown code runs; the feeds go on
                    procs[0].wait(10)
                    restart_at = time.monotonic() + 1.5
                    assert watcher.wait_alive(KEYS.alive("correction"), 0, TIMEOUT_S, exactly=True)
            # Scans 0 and 1 come twice (the first process's, then the second's: no snapshot yet
            # when it was killed); a count of distinct plots is reached before the last scan is
            # out whenever the two differ: wait for every scan.
            assert watch.wait_for(lambda s: _scans(s) >= set(range(40))), _scans(watch.samples)
            got = watch.messages(KEYS.corrected(""), KEYS)
        assert {p.scan for p in got} == set(range(40))  # nothing lost
    finally:
        for proc in [*procs, router]:
            stop(proc)


# TLS ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["bash", str(DEPLOY / "tls" / "make-certs.sh"), str(out)], check=True, capture_output=True
    )
    return out


def test_make_certs_keeps_the_ca_key_apart_from_what_the_router_mounts(certs):
    assert sorted(p.name for p in (certs / "router").iterdir()) == [
        "ca.pem",
        "router-key.pem",
        "router.pem",
    ]
    assert (certs / "ca" / "ca-key.pem").is_file()
    assert not list(certs.glob("*key*"))  # no key beside the public ca.pem


@pytest.fixture(scope="module")
def tls_bus(tmp_path_factory, certs) -> Iterator[Bus]:
    deployed = deploy(tmp_path_factory.mktemp("deploy-tls"), certs=certs)
    endpoint = free_endpoint().replace("tcp/", "tls/")
    with Node(router_settings(deployed, endpoint), "router", "tls"):
        yield Bus(deployed, endpoint)


def test_tls_clients_need_the_ca(tls_bus, certs):
    with open_session(tls_bus.client("remote")) as s:
        assert s.info.routers_zid()  # connected to the router
    with pytest.raises(BusError):  # no CA: the router is not trusted
        open_session(tls_bus.client("remote", tls_root_ca=certs / "router" / "router.pem"))


@pytest.mark.parametrize("mtls", [False, True], ids=["server-auth", "mutual"])
def test_with_mutual_tls_clients_need_their_own_certificate(tmp_path, certs, mtls):
    deployed = deploy(tmp_path, certs=certs)
    endpoint = free_endpoint().replace("tcp/", "tls/")
    settings = router_settings(deployed, endpoint, **{"transport/link/tls/enable_mtls": mtls})
    with Node(settings, "router", "tls"):
        own = {
            "tls_certificate": certs / "client" / "client.pem",
            "tls_private_key": certs / "client" / "client-key.pem",
        }
        with open_session(client(deployed, endpoint, "remote", **own)) as s:
            assert s.info.routers_zid()
        if mtls:
            with pytest.raises(BusError):
                open_session(client(deployed, endpoint, "remote"))  # no certificate of its own
        else:
            with open_session(client(deployed, endpoint, "remote")) as s:
                assert s.info.routers_zid()


def test_the_whole_pipeline_runs_over_tls_with_the_generated_identities(tls_bus, certs):
    """The shipped router config over tls/127.0.0.1, each service and feed under its generated
    identity: feeds in, corrections, tracks, state, liveliness; the shipped example client
    follows as the `remote` reader with the CA; a client without the CA sees nothing."""
    from errxfer.services.correction.service import CorrectionService
    from errxfer.services.correction.settings import CorrectionSettings
    from errxfer.services.tracker.service import TrackerService, TrackerSettings

    scenario = Scenario.model_validate({"steps": 15})
    correction = CorrectionService(
        CorrectionSettings.from_scenario(scenario), tls_bus.client("correction-a"), instance="a"
    )
    tracker = TrackerService(TrackerSettings.from_scenario(scenario), tls_bus.client("tracker"))
    example = subprocess.Popen(
        [sys.executable, str(DEPLOY / "examples" / "subscribe.py"), tls_bus.endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=_env(
            ERRXFER_USER="remote",
            ERRXFER_PASSWORD=tls_bus.deployed.passwords["remote"],
            ERRXFER_TLS_ROOT_CA=str(certs / "ca.pem"),
        ),
    )
    assert example.stdout is not None
    printed: list[str] = []
    reader = threading.Thread(
        target=lambda: printed.extend(example.stdout.readline() for _ in range(3)),  # type: ignore[union-attr]
        daemon=True,
    )
    try:
        with Node(tls_bus.client("correction-a"), "probe") as probe:
            assert probe.wait_subscribed(KEYS.corrected("R1"), TIMEOUT_S)  # the example's
        reader.start()
        with (
            Node(tls_bus.client("remote"), "remote") as remote,
            running(correction, tracker),
            Feeds(tls_bus, _messages(15, 1)) as feeds,
        ):
            watch = Observer(remote, KEYS.corrected("**"), f"{KEYS.root}/tracks/**")
            assert remote.wait_alive(KEYS.alive("correction", "a"), 1, TIMEOUT_S)
            assert remote.wait_alive(KEYS.alive("tracker"), 1, TIMEOUT_S)
            assert feeds.nodes["radar-R1"].wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
            for m in feeds.messages:
                feeds.publish(m)
            assert watch.wait_for(lambda s: sum("/corrected/" in x.key for x in s) >= 15)
            assert watch.wait_for(lambda s: sum("/tracks/R1/corrected/" in x.key for x in s) >= 10)
            assert [k for k, _ in remote.query_now(KEYS.state("R1"))] == ["errxfer/state/R1"]
            reader.join(TIMEOUT_S)
            assert [line.split()[0] for line in printed] == ["R1"] * 3
        with pytest.raises(BusError):
            open_session(tls_bus.client("remote", tls_root_ca=certs / "client" / "client.pem"))
    finally:
        example.kill()
        example.wait(10)


def _compose_env(bus: Bus, certs: Path, env_files: list[str], **overrides: str) -> dict[str, str]:
    """A compose service's environment from its env files (the repository's and the generated
    secrets'), with only what a container's network and mounts change written over it: the
    router's endpoint and the CA's path."""
    env: dict[str, str] = {}
    for name in env_files:
        path = bus.deployed.out / name.removeprefix("deploy/") if "secrets" in name else REPO / name
        for line in path.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                key, value = line.split("=", 1)
                env[key] = value
    env |= {
        "ERRXFER_CONNECT": json.dumps([bus.endpoint]),
        "ERRXFER_TLS_ROOT_CA": str(certs / "ca.pem"),
    }
    return _env(**(env | overrides))


def test_every_compose_healthcheck_passes_while_its_service_runs_and_fails_once_it_stops(
    tmp_path, tls_bus, certs
):
    """Each long-running compose service, started as docker-compose starts it (its command, its
    env files and generated identity, TLS, under the shipped ACL), makes its own healthcheck
    (`errxfer alive ...` under the service's identity) exit 0 within the check's time-out; once
    the services stop, every check fails. (No Docker engine here: the router is a Python router
    of the shipped config, the services are processes.)"""
    import yaml

    def free_port() -> str:
        return free_endpoint().rsplit(":", 1)[1]

    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    checked = {n: s for n, s in compose.items() if "build" in s and "healthcheck" in s}
    assert sorted(checked) == ["correction-a", "correction-b", "tracker", "viewer"]
    local = {  # a container's paths and binds, on this machine
        "/var/lib/errxfer": str(tmp_path / "state"),
        "/data/live.rrd": str(tmp_path / "live.rrd"),
        "0.0.0.0": "127.0.0.1",
    }
    envs = {
        name: _compose_env(
            tls_bus,
            certs,
            svc["env_file"],
            ERRXFER_CORRECT_STATE_DIR=local["/var/lib/errxfer"],
            ERRXFER_VIEW_WEB_PORT=free_port(),
            ERRXFER_VIEW_GRPC_PORT=free_port(),
        )
        for name, svc in checked.items()
    }

    def check(name: str) -> subprocess.Popen[str]:
        test = checked[name]["healthcheck"]["test"]
        assert test[:2] == ["CMD", "errxfer"]
        return subprocess.Popen(
            [*ERRXFER, *test[2:]], env=envs[name], stdout=subprocess.DEVNULL, text=True
        )

    def results(deadline_s: float) -> dict[str, int | None]:
        """Every check run at once, each given its own time-out (a check that outlives it has
        failed, as docker counts it)."""
        running_checks = {name: check(name) for name in checked}
        out: dict[str, int | None] = {}
        for name, proc in running_checks.items():
            try:
                out[name] = proc.wait(deadline_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                out[name] = None
        return out

    services = {
        name: subprocess.Popen(
            [*ERRXFER, *(local.get(word, word) for word in svc["command"])],
            env=envs[name],
            stdout=subprocess.DEVNULL,
            stderr=(tmp_path / f"{name}.log").open("w"),
            start_new_session=True,
        )
        for name, svc in checked.items()
    }
    try:
        with Node(tls_bus.client("remote"), "probe") as probe:
            for name in checked:
                key = KEYS.alive(*checked[name]["healthcheck"]["test"][3].split("/"))
                alive = probe.wait_alive(key, 1, 60)
                assert alive, (tmp_path / f"{name}.log").read_text()[-2000:]
        timeout_s = {
            n: float(s["healthcheck"]["timeout"].removesuffix("s")) for n, s in checked.items()
        }
        assert results(max(timeout_s.values()) + 10) == {name: 0 for name in checked}
    finally:
        for proc in services.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in services.values():
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    assert 0 not in results(30).values()
