"""`errxfer demo`: the whole pipeline on 127.0.0.1, with the RMSE table."""

from __future__ import annotations

import argparse
from pathlib import Path

from errxfer.services.cli.bus import zenoh_endpoint
from errxfer.services.cli.options import command
from errxfer.services.cli.scenario import add_scenario_arguments, load_scenario
from errxfer.services.cli.services import add_viewer_arguments, viewer_settings


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "demo",
        "the whole pipeline on 127.0.0.1, with the RMSE table",
        [
            "errxfer demo  # simulate, correct, track and view; write demo.rrd",
            "errxfer demo --fast --scans 100 --rho 0.9 --no-save  # a quick run, no recording",
            "errxfer demo --serve-web  # and watch it in the browser",
        ],
        description="The whole pipeline on 127.0.0.1: an embedded router, the simulator, the"
        " correction, the tracker and the viewer, then the RMSE table of raw and corrected"
        " plots and tracks.",
    )
    p.set_defaults(run=run)
    add_scenario_arguments(
        p,
        speed_default=20.0,
        rho="ρ of the simulated errors, which the correction assumes too (default: the scenario's)",
    )
    p.add_argument(
        "--listen",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="the embedded router's endpoint (default: a free 127.0.0.1 port)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures as JSON")
    add_viewer_arguments(p, save=Path("demo.rrd"))


def run(args: argparse.Namespace) -> int:
    from errxfer.services import demo
    from errxfer.services.bus.lifecycle import stop_on_signals

    scenario = load_scenario(args)
    viewer = viewer_settings(args)
    stop = stop_on_signals()
    result = demo.run_demo(
        scenario, args.seed, None if args.fast else args.speed, args.listen, viewer, stop=stop
    )
    print(
        f"errxfer demo: {result.scans} scans, {sum(result.published.values())} messages published, "
        f"{result.rejected} rejected, {'drained' if result.drained else 'NOT drained'}"
    )
    print(demo.table(result))
    print(f"\ntook {result.wall_s:.2f} s")
    if viewer.save is not None:
        print(f"wrote {viewer.save}")
    if args.json:
        demo.write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0 if result.drained or stop.is_set() else 1
