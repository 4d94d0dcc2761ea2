"""The pipeline's services, one command each: `router`, `simulate`, `track`, `view`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from errxfer.services.cli.bus import (
    add_bus_arguments,
    add_metrics_arguments,
    add_wait_for_argument,
    bus_settings,
)
from errxfer.services.cli.options import command, given, setting
from errxfer.services.cli.scenario import add_scenario_arguments, load_scenario, near_wall_clock
from errxfer.services.cli.sites import add_site_arguments, site_settings
from errxfer.services.tracker.service import TrackerSettings
from errxfer.services.viewer.service import ViewerSettings


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "router",
        "a zenoh router for deployments without zenohd",
        [
            "errxfer router  # listen on tcp/127.0.0.1:7447",
            "errxfer router --listen tcp/127.0.0.1:7500 --connect tcp/10.0.0.2:7447 --plain-tcp",
        ],
    )
    p.set_defaults(run=run_router)
    add_bus_arguments(p, mode="router", listen=["tcp/127.0.0.1:7447"], connect=[])
    add_metrics_arguments(p)

    p = command(
        sub,
        "simulate",
        "stream a scenario's radar, GPS and truth like live feeds",
        [
            "errxfer simulate  # the default scenario in real time, to tcp/127.0.0.1:7447",
            "errxfer simulate --scenario s.toml --speed 10 --wait-for correction",
            "errxfer simulate --fast --scans 50 --rho 0.9 --seed 3",
        ],
    )
    p.set_defaults(run=run_simulate)
    add_scenario_arguments(
        p,
        speed_default=1.0,
        rho="ρ of the simulated errors (default: the scenario's); a correction assumes its own"
        " (correct --rho)",
    )
    add_wait_for_argument(p)
    add_bus_arguments(p)
    add_metrics_arguments(p)

    p = command(
        sub,
        "track",
        "constant-velocity tracks from raw and corrected plots",
        [
            "errxfer track  # tracks of every sensor's raw and corrected plots",
            "errxfer track --accel-sigma 5 --max-missed 3 --site R1=0,0,30",
        ],
    )
    p.set_defaults(run=run_track)
    setting(
        p,
        TrackerSettings,
        "accel_sigma_mps2",
        "--accel-sigma",
        type=float,
        metavar="A",
        help="white-noise acceleration, m/s²",
    )
    setting(
        p,
        TrackerSettings,
        "max_missed_scans",
        "--max-missed",
        type=int,
        metavar="N",
        help="scans without update before a drop",
    )
    add_site_arguments(p, TrackerSettings)
    add_bus_arguments(p)
    add_metrics_arguments(p)

    p = command(
        sub,
        "view",
        "log everything on the bus to Rerun",
        [
            "errxfer view --spawn  # a local Rerun viewer",
            "errxfer view --serve-web  # the web viewer on 127.0.0.1",
            "errxfer view --save bus.rrd --rerun-connect rerun+http://HOST:9876/proxy",
        ],
    )
    p.set_defaults(run=run_view)
    add_viewer_arguments(p)
    setting(
        p,
        ViewerSettings,
        "web_bind",
        "--web-bind",
        metavar="ADDRESS",
        help="address the web viewer binds to",
    )
    setting(
        p,
        ViewerSettings,
        "log_hz",
        "--log-hz",
        type=float,
        metavar="HZ",
        help="batches logged per second",
    )
    setting(
        p,
        ViewerSettings,
        "max_clock_skew_s",
        "--max-clock-skew",
        metavar="S|off",
        help="refuse t_s further than S from the receive time; off for data on its own clock"
        " (a replay of an old recording)",
    )
    add_site_arguments(p, ViewerSettings)
    add_bus_arguments(p)
    add_metrics_arguments(p)


def add_viewer_arguments(p: argparse.ArgumentParser, save: Path | None = None) -> None:
    """The viewer's sinks, shared by view and demo (`save`: the command's own default file)."""
    if save is None:
        setting(
            p,
            ViewerSettings,
            "save",
            "--save",
            type=Path,
            metavar="FILE.rrd",
            help="write the recording to a file",
        )
    else:
        p.add_argument(
            "--save",
            type=Path,
            default=save,
            metavar="FILE.rrd",
            help="recording",
        )
        p.add_argument("--no-save", action="store_true", help="keep no recording")
    setting(
        p,
        ViewerSettings,
        "connect",
        "--rerun-connect",
        metavar="URL",
        help="stream to a Rerun viewer at this URL, e.g. rerun+http://HOST:9876/proxy",
    )
    setting(
        p,
        ViewerSettings,
        "serve_web",
        "--serve-web",
        action="store_const",
        const=True,
        help="serve the web viewer (127.0.0.1 unless --web-bind)",
    )
    for field, flag in (("web_port", "--web-port"), ("grpc_port", "--grpc-port")):
        setting(
            p,
            ViewerSettings,
            field,
            flag,
            type=int,
            metavar="PORT",
            help=f"the web viewer's {'page' if field == 'web_port' else 'gRPC'} port",
        )
    setting(
        p,
        ViewerSettings,
        "spawn",
        "--spawn",
        action="store_const",
        const=True,
        help="start a local Rerun viewer",
    )


def viewer_settings(args: argparse.Namespace) -> ViewerSettings:
    values = given(args, ViewerSettings) | site_settings(args)
    if getattr(args, "no_save", False):
        values.pop("save", None)
    elif getattr(args, "save", None) is not None:  # a command's own default file (demo)
        values["save"] = args.save
    return ViewerSettings(**values)


def run_router(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.bus.node import Node

    bus = bus_settings(args)
    stop = stop_on_signals()
    with Node(bus, "router", serve_metrics=True) as node:
        node.declare_alive()
        node.announce("routes every key")
        while not stop.wait(0.5):
            pass
    return 0


def run_simulate(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.simulator.service import publish_feed

    scenario = load_scenario(args)
    if "start_s" not in scenario.feed.model_fields_set:
        scenario = near_wall_clock(scenario, None if args.fast else args.speed)
    stop = stop_on_signals()
    counts = publish_feed(
        scenario,
        args.seed,
        bus_settings(args),
        stop,
        None if args.fast else args.speed,
        tuple(args.wait_for),
    )
    print("errxfer simulate: published " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0


def tracker_settings(args: argparse.Namespace) -> TrackerSettings:
    return TrackerSettings(**given(args, TrackerSettings) | site_settings(args))


def run_track(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.tracker.service import TrackerService

    TrackerService(tracker_settings(args), bus_settings(args)).run(stop_on_signals())
    return 0


def run_view(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.viewer.service import PortInUse, ViewerService

    try:
        service = ViewerService(viewer_settings(args), bus_settings(args))
    except PortInUse as e:
        print(f"errxfer view: {e}", file=sys.stderr)
        return 2
    service.run(stop_on_signals())
    return 0
