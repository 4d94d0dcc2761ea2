"""BusSettings -> zenoh.Config -> zenoh.Session."""

from __future__ import annotations

import json
from pathlib import Path

import json5
import zenoh

from services.bus.settings import BusSettings

#: Transmission queues deep enough for a service's bursts (a batch of corrected plots), so that
#: data sent with congestion control DROP is dropped only for a consumer that stays slow, never for
#: a burst: 16 batches of up to 64 KiB, and 20 ms of waiting before a sample is dropped.
QUEUES = {
    "transport/link/tx/queue/size/data": 16,
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop": 20_000,
}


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
        conf = zenoh.Config.from_file(str(settings.zenoh_config))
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
    return conf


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


def open_session(settings: BusSettings) -> zenoh.Session:
    return zenoh.open(zenoh_config(settings))
