"""A scenario from its file and the command line: the one merging of simulate, demo and
experiment (flags over the file over the model's defaults)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from errxfer.schemas.scenario import Scenario


def add_scenario_arguments(p: argparse.ArgumentParser, speed_default: float) -> None:
    """The flags of a command that streams a scenario (simulate, demo)."""
    p.add_argument("--scenario", type=Path, help="scenario file, JSON or TOML")
    p.add_argument("--scans", type=int, metavar="N", help="scans to stream (the scenario's steps)")
    p.add_argument(
        "--rho", type=float, metavar="R", help="ρ of the simulated errors and of the correction"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed",
        type=float,
        default=speed_default,
        metavar="F",
        help=f"F times real time (default {speed_default})",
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
    from errxfer.schemas.scenario import Scenario

    data = Scenario.load(path).model_dump(exclude_unset=True) if path else {}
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
