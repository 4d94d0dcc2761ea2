"""A scenario from its file and the command line: the one merging of simulate, demo and
experiment (flags over the file over the model's defaults)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from errxfer.schemas.scenario import Scenario
from errxfer.services.cli.options import bounded, from_file, name_field


def add_scenario_file_arguments(p: argparse.ArgumentParser, rho: str) -> None:
    """The scenario file and ρ, `rho` saying what ρ does in this command (README: "--rho")."""
    p.add_argument(
        "--scenario", type=Path, metavar="FILE", help="scenario file, JSON or TOML (Scenario.json)"
    )
    p.add_argument("--rho", type=float, metavar="R", help=rho)
    name_field(p, Scenario, "correlation.rho", "--rho", "rho")
    name_field(p, Scenario, "steps", "--scans", "scans")


def add_scenario_arguments(p: argparse.ArgumentParser, speed_default: float, rho: str) -> None:
    """The flags of a command that streams a scenario (simulate, demo)."""
    add_scenario_file_arguments(p, rho)
    p.add_argument("--scans", type=int, metavar="N", help="scans to stream (the scenario's steps)")
    p.add_argument("--seed", type=bounded(int, ge=0), default=0, help="random seed")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed",
        type=bounded(float, gt=0),
        default=speed_default,
        metavar="F",
        help="F times real time",
    )
    pace.add_argument("--fast", action="store_true", help="as fast as the bus takes it")


def merged_scenario(
    path: Path | None,
    steps: int | None = None,
    rho: float | None = None,
    correlation_model: str | None = None,
    gain: str | None = None,
) -> Scenario:
    """The scenario file (or the defaults) with what the command line gave written over it: a ρ
    replaces the file's ρ or α, a correlation model or gain replaces the file's."""
    data = from_file(path, Scenario.load).model_dump(exclude_unset=True) if path else {}
    correlation = dict(data.get("correlation", {}))
    if steps is not None:
        data["steps"] = steps
    if rho is not None:
        correlation["rho"] = rho
        correlation.pop("alpha_per_m", None)
    if correlation_model is not None:
        correlation["model"] = correlation_model
    if gain is not None:
        data["gain"] = gain
    if correlation:
        data["correlation"] = correlation
    return Scenario.model_validate(data)


def load_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario of a streaming command (`add_scenario_arguments`)."""
    return merged_scenario(args.scenario, args.scans, args.rho)


def near_wall_clock(scenario: Scenario, speed: float | None) -> Scenario:
    """The scenario stamped as a live feed would be: its data time runs at `speed` times the
    wall clock (None: as fast as the bus takes it), and is nearest it half-way, so that a
    correction checking the clock (`max_clock_skew_s`) takes it."""
    ahead_s = scenario.steps * scenario.dt_s * (1.0 - 1.0 / speed if speed else 1.0)
    feed = scenario.feed.model_copy(update={"start_s": max(0.0, time.time() - ahead_s / 2)})
    return scenario.model_copy(update={"feed": feed})
