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
    import contextlib
    import os
    import shutil
    import sys

    from errxfer.services import demo
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.viewer.service import PortInUse, WebViewer

    scenario = demo.with_demo_bias(load_scenario(args))
    viewer = viewer_settings(args)
    try:  # the web viewer's ports, before anything starts
        web = WebViewer(viewer) if viewer.serve_web else None
    except PortInUse as e:
        print(f"errxfer demo: {e}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    with web or contextlib.nullcontext():
        result = demo.run_demo(
            scenario,
            args.seed,
            None if args.fast else args.speed,
            args.listen,
            viewer,
            stop=stop,
            web=web,
        )
        drained = (
            "drained (every service took all it was sent)"
            if result.drained
            else "NOT drained (a service had not taken all it was sent when the demo ended)"
        )
        print(
            f"errxfer demo: {result.scans} scans, {sum(result.published.values())} messages"
            f" published, {result.rejected} rejected, {drained}"
        )
        print(demo.table(result))
        print(f"\ntook {result.wall_s:.2f} s")
        if viewer.save is not None:
            rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
            if not os.path.relpath(rerun).startswith(".."):  # .venv/bin/rerun, as in make run
                rerun = os.path.relpath(rerun)
            print(f"wrote {viewer.save} (open it with: {rerun} {viewer.save})")
        if args.json:
            demo.write_json(result, args.json)
            print(f"wrote {args.json}")
        if web is not None and not stop.is_set():
            print(f"errxfer demo: open {web.url} in a browser; serving until Ctrl-C", flush=True)
            stop.wait()
    return 0 if result.drained or stop.is_set() else 1
