"""`errxfer experiment`: the paper's Section 6 as a Monte-Carlo (Figs. 2 and 3)."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import get_args

from errxfer.schemas.scenario import Correlation, GainName, Scenario
from errxfer.services.cli.options import UsageError, bounded, command
from errxfer.services.cli.scenario import merged_scenario

PAPER_RHOS = (0.2, 0.5, 0.9, 0.99)


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "experiment",
        "the paper's Section 6 as a Monte-Carlo (Figs. 2 and 3)",
        [
            "errxfer experiment  # the paper's sweep of ρ, 200 runs each",
            "errxfer experiment --rho 0.9 --gain mmse --runs 50  # one ρ, the MMSE gain",
            "errxfer experiment --scenario s.toml --json out.json --plot fig.png",
        ],
        description=(
            "Monte-Carlo of error transfer and correction. Defaults are the paper's; a scenario "
            "file (JSON or TOML) sets any field, and flags override the file. Without --rho and "
            "without a correlation in the file, ρ sweeps the paper's 0.2, 0.5, 0.9 and 0.99."
        ),
    )
    p.set_defaults(run=run)
    p.add_argument(
        "--scenario", type=Path, metavar="FILE", help="scenario file, JSON or TOML (Scenario.json)"
    )
    p.add_argument(
        "--rho",
        type=bounded(float, ge=0, le=1),
        nargs="+",
        metavar="R",
        help="ρ values to sweep: each the ρ of the simulated errors and of the correction",
    )
    p.add_argument("--runs", type=bounded(int, ge=1), default=200, help="Monte-Carlo runs per ρ")
    p.add_argument("--seed", type=bounded(int, ge=0), default=0, help="random seed")
    p.add_argument(
        "--gain",
        choices=list(get_args(GainName)),
        help=f"random-error gain (default {Scenario.model_fields['gain'].default})",
    )
    p.add_argument(
        "--correlation",
        choices=list(get_args(Correlation.model_fields["model"].annotation)),
        help=f"what ρ means (default {Correlation.model_fields['model'].default})",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures as JSON")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="draw Figs. 2 and 3")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from errxfer.services.experiment import report
    from errxfer.services.experiment.montecarlo import sweep

    scenario = merged_scenario(args.scenario, correlation_model=args.correlation, gain=args.gain)
    rhos: Sequence[float] | None = args.rho
    if rhos is None and not {"rho", "alpha_per_m"} & scenario.correlation.model_fields_set:
        rhos = PAPER_RHOS

    start = time.perf_counter()
    total = scenario.steps * (len(rhos) if rhos is not None else 1)
    with tqdm(total=total, desc="experiment", unit="scan", disable=None, leave=False) as bar:
        try:
            results = sweep(scenario, rhos, args.runs, args.seed, progress=bar.update)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    elapsed = time.perf_counter() - start

    print(
        f"errxfer experiment: {args.runs} runs x {scenario.steps} scans x {len(results)} rho, "
        f"gain {scenario.gain}, correlation {scenario.correlation.model}, seed {args.seed}, "
        f"calibrator {scenario.calibrator.kind}"
    )
    print(report.table(results))
    print(f"\ntook {elapsed:.2f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = report.document(results, args.runs, args.seed, rhos)
        args.json.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    if args.plot:
        report.plot(results, args.plot)
        print(f"wrote {args.plot}")
    return 0
