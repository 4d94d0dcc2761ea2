"""`errxfer <command>`: parses the command line, builds the settings once, runs one thing.

One module per command group holds its flags, their translation into settings and its runner
(zenoh-python's examples/common/common.py: `add_*_arguments(parser)` beside `*_settings(args)`):
bus (the flags every bus command shares), sites (the radar sites' flags), scenario (a scenario
from its file and flags), experiment, schema, deploy, correct, services (router, simulate, track,
view), demo, ops (tail, state, alive) and recording (record, replay, import). A flag that lands in
a settings field shows that field's default and ERRXFER_* variable, read from the model.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from services.cli import correct, demo, deploy, experiment, ops, recording, schema, services
from services.cli.bus import bus_settings
from services.cli.correct import correction_settings
from services.cli.experiment import PAPER_RHOS
from services.cli.ops import bearing_summary
from services.cli.scenario import load_scenario, near_wall_clock
from services.cli.services import viewer_settings

__all__ = [
    "PAPER_RHOS",
    "bearing_summary",
    "build_parser",
    "bus_settings",
    "correction_settings",
    "load_scenario",
    "main",
    "near_wall_clock",
    "viewer_settings",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="errxfer",
        description="Error transfer and correction between radar measurements, over Eclipse Zenoh.",
    )
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    experiment.add_parser(sub)
    schema.add_parser(sub)
    deploy.add_parser(sub)
    services.add_parsers(sub)
    correct.add_parser(sub)
    ops.add_parsers(sub)
    recording.add_parsers(sub)
    demo.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    import logging

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from services.bus.settings import InsecureBus

    try:
        code: int = args.run(args)
    except InsecureBus as e:
        print(f"errxfer: refusing to start: {e}", file=sys.stderr)
        return 2
    return code
