"""The router's security from deploy/zenoh/, shown from the receiving side.

A Python router loads deploy/zenoh/router.json5 itself, with only its listen endpoint (a free
127.0.0.1 port) and the credentials file's path written over it; the TLS case adds the entries of
deploy/zenoh/tls-overrides.json5, with certificates made by deploy/tls/make-certs.sh.
"""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import json5
import pytest
import zenoh

from services.bus.node import Node
from services.bus.session import open_session
from services.bus.settings import BusSettings
from services.demo import free_endpoint

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ROUTER = DEPLOY / "zenoh" / "router.json5"
CREDENTIALS = DEPLOY / "zenoh" / "credentials.txt"
PASSWORDS = dict(line.split(":", 1) for line in CREDENTIALS.read_text().split())


def router_settings(endpoint: str, **overrides: object) -> BusSettings:
    return BusSettings(
        mode="router",
        zenoh_config=ROUTER,
        zenoh_overrides={
            "listen/endpoints": [endpoint],
            "transport/auth/usrpwd/dictionary_file": str(CREDENTIALS),
            **overrides,
        },
    )


def client(
    endpoint: str, user: str | None, password: str | None = None, **tls: Path
) -> BusSettings:
    pw = PASSWORDS.get(user or "") if password is None else password
    return BusSettings(
        mode="client",
        connect=[endpoint],
        user=user,
        password=pw,
        connect_timeout_s=2.0,
        **tls,  # type: ignore[arg-type]
    )


@pytest.fixture(scope="module")
def secured() -> Iterator[str]:
    endpoint = free_endpoint()
    with Node(router_settings(endpoint), "router", "secured"):
        yield endpoint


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


def put_and_check(endpoint: str, writer: str, key: str, marker: bytes) -> bool:
    """Does a put by `writer` on `key` reach a subscribed viewer?

    First the viewer's subscription is shown to work end to end (puts of the correction service,
    which may write corrected/**, until one arrives). Then the writer puts; a delivered put is
    waited for, and an absent one is judged after a later put of the correction service has
    arrived, plus a margin."""
    with open_session(client(endpoint, "viewer")) as viewer_session:
        catch = Catch(viewer_session, "errxfer/**")
        with (
            Node(client(endpoint, "correction"), "probe") as ok,
            Node(client(endpoint, writer), "w") as w,
        ):
            for _ in range(100):
                ok.session.put("errxfer/corrected/FENCE", b"ready")
                if catch.event.wait(0.1):
                    break
            assert catch.got, "the viewer's subscription never worked"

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
            ok.session.put("errxfer/corrected/FENCE", b"fence")
            assert fence.wait(5.0)
            return arrived.wait(0.5)


def test_a_sensor_may_put_plots(secured):
    assert put_and_check(secured, "sensor", "errxfer/radar/R1", b"plot")


def test_a_sensor_cannot_put_corrected_plots(secured):
    assert not put_and_check(secured, "sensor", "errxfer/corrected/R1", b"forged-by-sensor")


def test_a_read_only_client_cannot_put_corrected_plots(secured):
    assert not put_and_check(secured, "remote", "errxfer/corrected/R1", b"forged-by-remote")


def test_the_correction_service_may_put_corrected_plots(secured):
    assert put_and_check(secured, "correction", "errxfer/corrected/R1", b"genuine")


def test_only_the_correction_service_answers_state_queries(secured):
    with (
        Node(client(secured, "correction"), "correction") as corr,
        Node(client(secured, "tracker"), "t") as trk,
    ):
        from schemas.messages import BiasState

        state = BiasState(
            sensor_id="R1",
            calibrator="cumulative",
            range_m=1.0,
            bearing_rad=0.0,
            variance_range_m2=1.0,
            variance_bearing_rad2=1e-8,
            samples=3,
        )
        corr.answer("errxfer/state/**", lambda: {"errxfer/state/R1": state})
        trk.answer("errxfer/state/**", lambda: {"errxfer/state/R9": state})
        with Node(client(secured, "remote"), "remote") as remote:
            keys = []
            for _ in range(20):
                keys = [k for k, _ in remote.query_now("errxfer/state/**", timeout_s=0.5)]
                if keys:
                    break
            assert keys == ["errxfer/state/R1"]


@pytest.mark.parametrize(("user", "password"), [("sensor", "wrong"), ("nobody", "x"), (None, None)])
def test_a_wrong_or_missing_password_cannot_open_a_session(secured, user, password):
    with pytest.raises(zenoh.ZError):
        open_session(client(secured, user, password or ""))


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["bash", str(DEPLOY / "tls" / "make-certs.sh"), str(out)], check=True, capture_output=True
    )
    return out


def tls_router(endpoint: str, certs: Path, mtls: bool) -> BusSettings:
    overrides = json5.loads((DEPLOY / "zenoh" / "tls-overrides.json5").read_text())
    overrides = {
        k: str(certs / Path(v).name) if isinstance(v, str) and v.endswith(".pem") else v
        for k, v in overrides.items()
    }
    overrides["listen/endpoints"] = [endpoint]
    overrides["transport/link/tls/enable_mtls"] = mtls
    return router_settings(endpoint, **overrides)


@pytest.mark.parametrize("mtls", [False, True], ids=["server-auth", "mutual"])
def test_tls_clients_need_the_ca_and_with_mutual_tls_their_own_certificate(certs, mtls):
    endpoint = free_endpoint().replace("tcp/", "tls/")
    with Node(tls_router(endpoint, certs, mtls), "router", "tls"):
        with_ca = {"tls_root_ca": certs / "ca.pem"}
        own = {"tls_certificate": certs / "client.pem", "tls_private_key": certs / "client-key.pem"}
        with open_session(client(endpoint, "remote", **with_ca, **own)) as s:
            assert s.info.routers_zid()  # connected to the router
        with pytest.raises(zenoh.ZError):
            open_session(client(endpoint, "remote", **own))  # no CA: the router is not trusted
        if mtls:
            with pytest.raises(zenoh.ZError):
                open_session(client(endpoint, "remote", **with_ca))  # no certificate of its own
        else:
            with open_session(client(endpoint, "remote", **with_ca)) as s:
                assert s.info.routers_zid()


def test_the_whole_pipeline_runs_through_the_secured_router_with_its_own_identities(secured):
    """The ACL lets every service do its job: feeds in, corrections, tracks, state, liveliness."""
    from schemas import Scenario
    from schemas.keys import Keys
    from services.correction.service import CorrectionService
    from services.correction.settings import CorrectionSettings
    from services.simulator.service import publish_feed
    from services.tracker.service import TrackerService, TrackerSettings
    from tests.integration.conftest import TIMEOUT_S, Observer, running

    keys = Keys()
    scenario = Scenario.model_validate({"steps": 15})
    correction = CorrectionService(
        CorrectionSettings.from_scenario(scenario), client(secured, "correction")
    )
    tracker = TrackerService(TrackerSettings.from_scenario(scenario), client(secured, "tracker"))
    with Node(client(secured, "remote"), "remote") as remote, running(correction, tracker):
        watch = Observer(remote, keys.corrected("**"), "errxfer/tracks/**")
        assert remote.wait_alive(keys.alive("correction"), 1, TIMEOUT_S)
        assert remote.wait_alive(keys.alive("tracker"), 1, TIMEOUT_S)
        publish_feed(
            scenario,
            1,
            client(secured, "simulator"),
            threading.Event(),
            None,
            wait_for=("correction", "tracker"),
        )
        assert watch.wait_for(lambda s: sum("/corrected/" in x.key for x in s) >= 15)
        assert watch.wait_for(lambda s: sum("/tracks/R1/corrected/" in x.key for x in s) >= 10)
        assert [k for k, _ in remote.query_now(keys.state("R1"))] == ["errxfer/state/R1"]
