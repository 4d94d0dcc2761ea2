"""The bus flags every bus command shares, and their translation into `BusSettings`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError

from errxfer.services.bus.settings import BusSettings, Endpoint
from errxfer.services.cli.options import (
    UsageError,
    from_file,
    given,
    name_field,
    setting,
    setting_help,
    variable,
)

_ENDPOINT: TypeAdapter[str] = TypeAdapter(Endpoint)


def zenoh_endpoint(value: str) -> str:
    """A `--connect` or `--listen` value: a zenoh endpoint, never a Rerun viewer's URL."""
    if value.startswith("rerun"):
        raise argparse.ArgumentTypeError(
            f"takes zenoh endpoints; for the Rerun viewer {value!r} use --rerun-connect {value}"
        )
    try:
        return _ENDPOINT.validate_python(value)
    except ValidationError:
        raise argparse.ArgumentTypeError(
            f"not a zenoh endpoint (PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447), got {value!r}"
        ) from None


def zenoh_overrides(path: str) -> dict[str, Any]:
    """A `--zenoh-overrides` file: one json5 object of zenoh config entries."""
    import json5

    data = from_file(Path(path), lambda p: json5.loads(p.read_text(encoding="utf-8")))
    if not isinstance(data, dict):
        raise UsageError(f"{path}: must hold one json5 object of config entries")
    return data


def add_bus_arguments(p: argparse.ArgumentParser, **defaults: object) -> None:
    """The bus flags; `defaults` are the command's own (under the ERRXFER_* variables), shown in
    the help and used by `bus_settings`."""
    p.set_defaults(bus_defaults=defaults)
    g = p.add_argument_group("bus (override ERRXFER_* variables)")

    def option(field: str, *flags: str, help: str, **kwargs: Any) -> None:
        if field in defaults:
            help = setting_help(BusSettings, field, help, defaults[field])
            dest = variable(BusSettings, field)
            g.add_argument(*flags, dest=dest, help=help, **kwargs)
            name_field(g, BusSettings, field, flags[0], dest, dest)
        else:
            setting(g, BusSettings, field, *flags, help=help, **kwargs)

    option(
        "connect",
        "--connect",
        action="append",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447",
    )
    option(
        "listen",
        "--listen",
        action="append",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)",
    )
    option(
        "connect_timeout_s",
        "--connect-timeout",
        type=float,
        metavar="S",
        help="how long opening the session waits for its first connection, s (-1: forever)",
    )
    option("mode", "--mode", choices=["peer", "client", "router"], help="zenoh mode")
    option("zenoh_config", "--zenoh-config", type=Path, metavar="FILE", help="zenoh json5 file")
    option("root", "--root", metavar="ROOT", help="root of the key expressions")
    option(
        "user",
        "--user",
        metavar="NAME",
        help="user name for the router (password: ERRXFER_PASSWORD)",
    )
    option(
        "tls_root_ca",
        "--tls-root-ca",
        type=Path,
        metavar="PEM",
        help="CA certificate of the router's",
    )
    option(
        "tls_certificate",
        "--tls-certificate",
        type=Path,
        metavar="PEM",
        help="own certificate (mutual TLS; a router's)",
    )
    option(
        "tls_private_key",
        "--tls-private-key",
        type=Path,
        metavar="PEM",
        help="key of --tls-certificate",
    )
    option(
        "zenoh_overrides",
        "--zenoh-overrides",
        type=zenoh_overrides,
        metavar="FILE",
        help="json5 object of zenoh config entries written last",
    )
    option(
        "allow_plain_tcp",
        "--plain-tcp",
        action="store_const",
        const=True,
        help="allow unencrypted tcp/ endpoints beyond loopback",
    )
    option(
        "allow_example_credentials",
        "--insecure-test-credentials",
        action="store_const",
        const=True,
        help="tests only: accept *-example-password credentials",
    )


def add_metrics_arguments(p: argparse.ArgumentParser) -> None:
    """The metrics endpoint's flags, for the commands that run long (the one-shot ones, such as
    `alive`, never serve it, whatever the environment says)."""
    g = p.add_argument_group("metrics")
    setting(
        g,
        BusSettings,
        "metrics_port",
        "--metrics-port",
        type=int,
        metavar="PORT",
        help="serve Prometheus metrics on http://HOST:PORT/metrics (0: a free port)",
    )
    setting(
        g,
        BusSettings,
        "metrics_host",
        "--metrics-host",
        metavar="HOST",
        help="address the metrics endpoint binds to",
    )


def add_wait_for_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="SERVICE",
        help="first wait until this service is alive (repeatable)",
    )


def bus_settings(args: argparse.Namespace) -> BusSettings:
    """The bus settings: flags over ERRXFER_* variables over the command's defaults over the
    model's own."""
    env = BusSettings()
    defaults: dict[str, Any] = getattr(args, "bus_defaults", {})
    values = {k: v for k, v in defaults.items() if k not in env.model_fields_set}
    return BusSettings(**values | given(args, BusSettings))
