"""`errxfer <command>`: parses the command line, builds the settings once, runs one thing.

One module per command group holds its flags, their translation into settings and its runner
(zenoh-python's examples/common/common.py: `add_*_arguments(parser)` beside `*_settings(args)`):
bus (the flags every bus command shares), sites (the radar sites' flags), scenario (a scenario
from its file and flags), experiment, schema, deploy, correct, services (router, simulate, track,
view), demo, ops (tail, state, alive) and recording (record, replay, import). A flag that lands in
a settings field shows that field's default and ERRXFER_* variable, read from the model (options).

A command imports only its own group (its help reads its settings models, which import their
services): `errxfer alive` stays a light health check.

Errors are handled here, once for every command (`main`): an ordinary mistake (a flag's value
out of its setting's bounds, a file that is missing, malformed or holds an unknown field, a
zenoh endpoint refused or a router not reached in time) ends in one line naming the flag,
variable or file and what was wrong, exit status 2; anything else is an internal error, one
line and exit status 1. `--debug` shows the traceback instead.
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


LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def add_global_options(p: argparse.ArgumentParser, top: bool) -> None:
    """The options taken before or after the command (after it, `top` False: unset, they leave
    the value given before it)."""

    def default(value: object) -> object:
        return value if top else argparse.SUPPRESS

    p.add_argument(
        "--log-level",
        type=str.upper,
        choices=LEVELS,
        default=default("WARNING"),
        metavar="LEVEL",
        help=f"logging level (any case): {', '.join(LEVELS)}",
    )
    p.add_argument(
        "--debug",
        action="store_true",
        default=default(False),
        help="on an error, show its traceback instead of one line",
    )


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or (`command`) of that command's group only."""
    from errxfer.services.cli.options import Help

    parser = argparse.ArgumentParser(
        prog="errxfer",
        description="Error transfer and correction between radar measurements, over Eclipse Zenoh.",
        epilog="`errxfer COMMAND --help` shows a command's options and examples.",
        formatter_class=Help,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_global_options(parser, top=True)
    add_log_format_argument(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    groups = [GROUPS[command]] if command in GROUPS else dict.fromkeys(GROUPS.values())
    for group in groups:
        importlib.import_module(f"errxfer.services.cli.{group}").add_parsers(sub)
    for each in sub.choices.values():
        add_global_options(each, top=False)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The command named on the command line, if any (before the whole parser is built): the
    first word that names one (what comes before it are global options and their values)."""
    return next((a for a in argv if a in GROUPS), None)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its ordinary mistakes end in one line and exit status 2 (see above)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args: argparse.Namespace | None = None
    try:
        args = build_parser(_command(argv)).parse_args(argv)
        configure_logging(args.log_level, log_settings(args))
        code: int = args.run(args)
    except KeyboardInterrupt:  # Ctrl-C before a command's own handler (stop_on_signals) is set
        print("errxfer: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug if args is not None else "--debug" in argv:
            raise
        from errxfer.services.cli.options import explain

        line, code = explain(exc, args)
        print(line, file=sys.stderr)
    return code
