"""BusSettings -> zenoh.Config -> zenoh.Session."""

from __future__ import annotations

import functools
import json
import logging
import os
import re
import threading
from pathlib import Path

import json5
import zenoh

from errxfer.services.bus.settings import (
    QUEUES,
    BusError,
    BusSettings,
    check_endpoints,
    check_passwords,
)

log = logging.getLogger(__name__)

#: Opening a session that has not connected after this long says that it is waiting, for what.
WAIT_NOTICE_S = 0.2


def file_enables_multicast(path: Path) -> bool:
    """True only when the json5 file itself sets scouting.multicast.enabled to true."""
    data = json5.loads(path.read_text(encoding="utf-8"))
    scouting = data.get("scouting", {}) if isinstance(data, dict) else {}
    multicast = scouting.get("multicast", {}) if isinstance(scouting, dict) else {}
    return isinstance(multicast, dict) and multicast.get("enabled") is True


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The zenoh configuration for these settings, multicast scouting off unless a file says on."""
    explicit = settings.model_fields_set
    if settings.zenoh_config is not None:
        try:
            conf = zenoh.Config.from_file(str(settings.zenoh_config))
        except zenoh.ZError as exc:
            raise BusError(f"{settings.zenoh_config}: {_said(exc)}") from exc
        multicast = file_enables_multicast(settings.zenoh_config)
    else:
        conf = zenoh.Config()
        multicast = False
        explicit = explicit | {"mode", "connect", "listen", "connect_timeout_s"}
    if "mode" in explicit:
        conf.insert_json5("mode", json.dumps(settings.mode))
    if "connect" in explicit:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if "listen" in explicit:
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    if "connect_timeout_s" in explicit:
        timeout_ms = (
            -1 if settings.connect_timeout_s < 0 else int(settings.connect_timeout_s * 1000)
        )
        conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5(
            "connect/retry",
            '{"period_init_ms": 100, "period_max_ms": 2000, "period_increase_factor": 2}',
        )
    if settings.user is not None:
        auth = {"user": settings.user}
        if settings.password is not None:
            auth["password"] = settings.password.get_secret_value()
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    for key, value in _tls(settings).items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    for key, value in QUEUES.items():
        conf.insert_json5(key, json.dumps(value))
    for key, value in settings.zenoh_overrides.items():
        conf.insert_json5(key, json.dumps(value))
    if "scouting/multicast/enabled" not in settings.zenoh_overrides:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    _refuse_insecure(settings, conf)
    return conf


def _refuse_insecure(settings: BusSettings, conf: zenoh.Config) -> None:
    """InsecureBus for what the final configuration (files, overrides, settings) would expose:
    plain endpoints beyond loopback, an example password, a credentials file holding one."""
    if not settings.allow_plain_tcp:
        endpoints: list[str] = []
        for path in ("connect/endpoints", "listen/endpoints"):
            value = json.loads(conf.get_json(path))
            endpoints += value.get(settings.mode, []) if isinstance(value, dict) else value
        check_endpoints(endpoints)
    if settings.allow_example_credentials:
        return
    if settings.password is not None:
        check_passwords([settings.password.get_secret_value()], "ERRXFER_PASSWORD")
    dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    if dictionary:
        lines = Path(dictionary).read_text(encoding="utf-8").split()
        check_passwords((line.split(":", 1)[-1] for line in lines), dictionary)


def _tls(settings: BusSettings) -> dict[str, object]:
    """TLS entries: a router listens with its certificate (and checks clients' against the CA when
    it has one: mutual TLS); a client checks the router against the CA and, given a certificate
    of its own, presents it (mutual TLS)."""
    out: dict[str, object] = {}
    if settings.tls_root_ca is not None:
        out["root_ca_certificate"] = str(settings.tls_root_ca)
    if (settings.tls_certificate is None) != (settings.tls_private_key is None):
        raise ValueError("give both tls_certificate and tls_private_key, or neither")
    if settings.tls_certificate is not None and settings.tls_private_key is not None:
        side = "listen" if settings.mode == "router" else "connect"
        out[f"{side}_certificate"] = str(settings.tls_certificate)
        out[f"{side}_private_key"] = str(settings.tls_private_key)
        out["enable_mtls"] = settings.mode != "router" or settings.tls_root_ca is not None
    return out


@functools.cache
def zenoh_log() -> None:
    """Zenoh's own log, once per process, when RUST_LOG asks for it (its filter, e.g. `error`
    or `zenoh=info`). Zenoh writes it itself, in its own format, on stdout: without RUST_LOG it
    is left off, so that stdout stays the commands' own (`tail`'s JSON lines, `state`)."""
    if os.environ.get("RUST_LOG"):
        zenoh.init_log_from_env_or("error")


def _said(exc: zenoh.ZError) -> str:
    """What zenoh's error says, without the places in its sources."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc))


def _configured(conf: zenoh.Config, path: str, mode: str) -> object:
    """An entry of the final configuration, its mode's value where it has one per mode."""
    value = json.loads(conf.get_json(path))
    return value.get(mode) if isinstance(value, dict) else value


def open_session(settings: BusSettings) -> zenoh.Session:
    """A session for these settings. While the first connection is not made it says once, soon,
    that it waits, for which endpoints and how long; a refused configuration (a bad or busy
    endpoint) or no router in time is a BusError of one line."""
    zenoh_log()
    conf = zenoh_config(settings)
    endpoints = _configured(conf, "connect/endpoints", settings.mode) or []
    timeout_ms = _configured(conf, "connect/timeout_ms", settings.mode)
    limit = (
        "no time limit"
        if not isinstance(timeout_ms, int | float) or timeout_ms < 0
        else f"up to {timeout_ms / 1000:g} s"
    )
    where = ", ".join(map(str, endpoints)) if isinstance(endpoints, list) else str(endpoints)
    notice = threading.Timer(
        WAIT_NOTICE_S,
        log.warning,
        ("waiting for a zenoh router at %s (%s; ERRXFER_CONNECT_TIMEOUT_S)", where, limit),
    )
    notice.daemon = True
    if endpoints:
        notice.start()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        text = _said(exc)
        if "Unable to connect" in text:
            raise BusError(
                f"could not connect to a zenoh router at {where} ({limit}): none is running there,"
                " or it refuses these credentials or certificates"
            ) from exc
        raise BusError(f"zenoh refused the session's configuration: {text}") from exc
    finally:
        notice.cancel()
