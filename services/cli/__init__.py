"""`errxfer <command>`: parses the command line, builds the settings once, runs one thing.

One module per command group holds its flags, their translation into settings and its runner
(zenoh-python's examples/common/common.py: `add_*_arguments(parser)` beside `*_settings(args)`):
bus (the flags every bus command shares), sites (the radar sites' flags), scenario (a scenario
from its file and flags), experiment, schema, deploy, correct, services (router, simulate, track,
view), demo, ops (tail, state, alive) and recording (record, replay, import). A flag that lands in
a settings field shows that field's default and ERRXFER_* variable, read from the model (options).

A command imports only its own group (its help reads its settings models, which import their
services): `errxfer alive` stays a light health check.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from errxfer import __version__
from errxfer.services.cli.logs import add_log_format_argument, configure_logging, log_settings

if TYPE_CHECKING:
    from errxfer.services.cli.bus import bus_settings
    from errxfer.services.cli.correct import correction_settings
    from errxfer.services.cli.experiment import PAPER_RHOS
    from errxfer.services.cli.ops import bearing_summary
    from errxfer.services.cli.scenario import load_scenario, near_wall_clock
    from errxfer.services.cli.services import tracker_settings, viewer_settings

__all__ = [
    "PAPER_RHOS",
    "bearing_summary",
    "build_parser",
    "bus_settings",
    "correction_settings",
    "load_scenario",
    "main",
    "near_wall_clock",
    "tracker_settings",
    "viewer_settings",
]

#: Each command's group: the module under services/cli/ that defines it.
GROUPS = {
    "experiment": "experiment",
    "schema": "schema",
    "deploy-config": "deploy",
    "router": "services",
    "simulate": "services",
    "correct": "correct",
    "track": "services",
    "view": "services",
    "tail": "ops",
    "state": "ops",
    "alive": "ops",
    "record": "recording",
    "replay": "recording",
    "import": "recording",
    "demo": "demo",
}

_EXPORTS = {
    "PAPER_RHOS": "experiment",
    "bearing_summary": "ops",
    "bus_settings": "bus",
    "correction_settings": "correct",
    "load_scenario": "scenario",
    "near_wall_clock": "scenario",
    "tracker_settings": "services",
    "viewer_settings": "services",
}


def __getattr__(name: str) -> Any:
    """The re-exported names, imported when first used (see the module's docstring)."""
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"errxfer.services.cli.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or (`command`) of that command's group only."""
    parser = argparse.ArgumentParser(
        prog="errxfer",
        description="Error transfer and correction between radar measurements, over Eclipse Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    add_log_format_argument(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    groups = [GROUPS[command]] if command in GROUPS else dict.fromkeys(GROUPS.values())
    for group in groups:
        importlib.import_module(f"errxfer.services.cli.{group}").add_parsers(sub)
    return parser


def _command(argv: Sequence[str] | None) -> str | None:
    """The command named on the command line, if any (before the whole parser is built)."""
    first = argparse.ArgumentParser(add_help=False)
    first.add_argument("--log-level")
    first.add_argument("--log-format")
    first.add_argument("command", nargs="?")
    known, _ = first.parse_known_args(argv)
    command: str | None = known.command
    return command


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser(_command(argv)).parse_args(argv)
    configure_logging(args.log_level, log_settings(args))
    from errxfer.services.bus.metrics import MetricsUnavailable
    from errxfer.services.bus.settings import InsecureBus

    try:
        code: int = args.run(args)
    except InsecureBus as e:
        print(f"errxfer: refusing to start: {e}", file=sys.stderr)
        return 2
    except MetricsUnavailable as e:
        print(f"errxfer: {e}", file=sys.stderr)
        return 2
    return code
