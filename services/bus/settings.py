"""The bus settings every command shares: one pydantic-settings model, env prefix ERRXFER_."""

from __future__ import annotations

import difflib
import ipaddress
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, SecretStr, StringConstraints, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

Endpoint = Annotated[
    str,
    StringConstraints(pattern=r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$"),
    Field(description="a zenoh locator, e.g. tcp/127.0.0.1:7447"),
]


def _off(value: object) -> object:
    """`off` (a flag's or a variable's word for None) turns the clock-skew check off."""
    return None if isinstance(value, str) and value.strip().lower() in ("off", "none") else value


#: A service's clock-skew bound (`services.core.skew`), s, or None (`off`): data on its own
#: clock (a simulation, a replay of an old recording).
MaxClockSkewS = Annotated[float | None, BeforeValidator(_off)]

#: Transmission queues deep enough for a service's bursts (a batch of corrected plots), so that
#: data sent with congestion control DROP is dropped only for a consumer that stays slow, never for
#: a burst: 16 batches of up to 64 KiB, and 20 ms of waiting before a sample is dropped.
QUEUES = {
    "transport/link/tx/queue/size/data": 16,
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop": 20_000,
}

#: A password of this form is an example, not a secret (every password once shipped ended so).
EXAMPLE_PASSWORD_SUFFIX = "-example-password"
PLAIN_PROTOCOLS = frozenset({"tcp", "udp", "ws"})  # readable on the wire


#: The env prefix of every settings model (the bus's is the shortest: a variable under a longer
#: one is that model's), and the variables under them that are no setting.
PREFIXES = ("ERRXFER_", "ERRXFER_CORRECT_", "ERRXFER_TRACK_", "ERRXFER_VIEW_", "ERRXFER_LOG_")
NOT_SETTINGS = frozenset({"ERRXFER_COMMAND"})  # the systemd unit's command line


def unknown_variables(model: type[BaseSettings], environ: Mapping[str, str]) -> list[str]:
    """The variables under `model`'s env prefix (not a longer prefix's) that name none of its
    settings, each with the nearest that does, if one is near: a misspelt variable would else
    be dropped without a word (the environment is read field by field)."""
    prefix = str(model.model_config.get("env_prefix", "")).upper()
    longer = tuple(p for p in PREFIXES if p != prefix and p.startswith(prefix))
    known = [f"{prefix}{name}".upper() for name in model.model_fields]
    unknown = []
    for name in sorted(k.upper() for k in environ):
        ours = name.startswith(prefix) and not name.startswith(longer)
        if ours and name not in known and name not in NOT_SETTINGS:
            near = difflib.get_close_matches(name, known, n=1)
            unknown.append(f"{name} (did you mean {near[0]}?)" if near else name)
    return unknown


class StrictSettings(BaseSettings):
    """Settings that refuse a variable under their env prefix that names none of them, as they
    refuse a keyword argument that does (`extra="forbid"`)."""

    @model_validator(mode="after")
    def _every_variable_a_setting(self) -> StrictSettings:
        unknown = unknown_variables(type(self), os.environ)
        if unknown:
            raise ValueError(f"{', '.join(unknown)}: not a setting ({type(self).__name__})")
        return self


class BusError(Exception):
    """The bus cannot be joined as configured (an endpoint refused, no router in time): its
    message is one line for the user."""


class InsecureBus(BusError, ValueError):
    """A bus configuration that would expose the deployment: refused at start-up."""


def is_example_password(password: str) -> bool:
    return password.endswith(EXAMPLE_PASSWORD_SUFFIX)


def check_passwords(passwords: Iterable[str], where: str) -> None:
    """InsecureBus if any password is a shipped example."""
    if any(is_example_password(p) for p in passwords):
        raise InsecureBus(
            f"{where} holds an example password (*{EXAMPLE_PASSWORD_SUFFIX}): generate"
            " credentials with `errxfer deploy-config`, or set ERRXFER_ALLOW_EXAMPLE_CREDENTIALS=1"
            " (--insecure-test-credentials) for a test"
        )


def is_loopback(endpoint: str) -> bool:
    """True for an endpoint on this host only: 127.0.0.0/8, ::1 or localhost."""
    address = re.split(r"[?#]", endpoint.split("/", 1)[1], maxsplit=1)[0]  # no metadata, config
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_endpoints(endpoints: Iterable[str]) -> None:
    """InsecureBus if an endpoint is plain (tcp, udp, ws) and reaches beyond this host."""
    plain = [e for e in endpoints if e.split("/", 1)[0] in PLAIN_PROTOCOLS and not is_loopback(e)]
    if plain:
        raise InsecureBus(
            f"plain endpoint(s) {', '.join(plain)} beyond loopback: user names, passwords and"
            " data would be readable on the wire; use tls/ (ERRXFER_TLS_ROOT_CA), or set"
            " ERRXFER_ALLOW_PLAIN_TCP=1 (--plain-tcp)"
        )


class BusSettings(StrictSettings):
    """Where and how a service joins the zenoh bus.

    Flags (`--mode`, `--connect`, `--listen`, `--zenoh-config`, `--root`) override ERRXFER_*
    variables, which override the defaults. With `zenoh_config`, the json5 file is the base and the
    settings given explicitly are written over it. Multicast scouting is off unless that file turns
    it on.
    """

    model_config = SettingsConfigDict(env_prefix="ERRXFER_", extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = Field(default="client", description="zenoh mode")
    connect: list[Endpoint] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="endpoints to connect to"
    )
    listen: list[Endpoint] = Field(default_factory=list, description="endpoints to listen on")
    root: str = Field(default="errxfer", description="root of every key expression")
    zenoh_config: Path | None = Field(default=None, description="a zenoh json5 config file")
    connect_timeout_s: float = Field(
        default=30.0,
        ge=-1,
        description="how long opening a session waits for its first connection, s (-1: forever);"
        " after that the session reconnects by itself, e.g. across a router restart",
    )
    recovery: bool = Field(
        default=True,
        description="publish and subscribe with zenoh's advanced publishers and subscribers: a"
        " publisher caches its last samples and sends heartbeats, a subscriber recovers what it"
        " missed (e.g. across a router restart) and counts what it could not recover",
    )
    recovery_cache: int = Field(default=20_000, ge=1, description="samples cached per key")
    recovery_cache_batches: int = Field(
        default=1_000,
        ge=1,
        description="samples cached per key of a batch kind (RadarScan, CorrectedScan): one holds"
        " a whole scan, so fewer are kept (memory stays bounded)",
    )
    history_s: float = Field(
        default=10.0,
        ge=0,
        description="a starting subscriber fetches the publishers' cached samples of the last"
        " this many seconds (0: none): a restarted service catches up on what it missed",
    )
    heartbeat_s: float = Field(default=0.5, gt=0, description="publishers' heartbeat period, s")
    user: str | None = Field(default=None, description="user name for the router's usrpwd auth")
    password: SecretStr | None = Field(default=None, description="its password")
    tls_root_ca: Path | None = Field(
        default=None, description="CA certificate that signed the router's"
    )
    tls_certificate: Path | None = Field(
        default=None,
        description="this node's certificate: a client's for mutual TLS, a router's for tls/",
    )
    tls_private_key: Path | None = Field(default=None, description="the key of tls_certificate")
    allow_plain_tcp: bool = Field(
        default=False,
        description="allow plain tcp/, udp/ or ws/ endpoints beyond loopback (unencrypted: only"
        " on a network that is private by other means)",
    )
    allow_example_credentials: bool = Field(
        default=False,
        description="tests only: allow a password ending in -example-password (a router: in its"
        " credentials file)",
    )
    metrics_port: int | None = Field(
        default=None,
        ge=0,
        le=65_535,
        description="serve Prometheus metrics on http://metrics_host:PORT/metrics from each"
        " long-running service (0: a free port, named in the start-up line); none: off",
    )
    metrics_host: str = Field(
        default="127.0.0.1",
        min_length=1,
        max_length=253,
        description="address the metrics endpoint binds to (0.0.0.0: every interface)",
    )
    zenoh_overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="zenoh config entries written last, by path: {'listen/endpoints': [...]}",
    )
