"""`errxfer <command>`: parses the command line, builds the settings once, runs one thing."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

PAPER_RHOS = (0.2, 0.5, 0.9, 0.99)


def _experiment_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "experiment",
        help="the paper's Section 6 as a Monte-Carlo (Figs. 2 and 3)",
        description=(
            "Monte-Carlo of error transfer and correction. Defaults are the paper's; a scenario "
            "file (JSON or TOML) sets any field, and flags override the file. Without --rho and "
            "without a correlation in the file, ρ sweeps the paper's 0.2, 0.5, 0.9 and 0.99."
        ),
    )
    p.add_argument(
        "--scenario", type=Path, help="scenario file, JSON or TOML (schemas/json/Scenario.json)"
    )
    p.add_argument(
        "--rho", type=float, nargs="+", metavar="R", help="ρ values to sweep, each in [0, 1]"
    )
    p.add_argument("--runs", type=int, default=200, help="Monte-Carlo runs per ρ (default 200)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--gain", choices=["paper", "mmse"], help="random-error gain (default: paper)")
    p.add_argument(
        "--correlation",
        choices=["variance_share", "coefficient"],
        help="what ρ means (default: variance_share)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures as JSON")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="draw Figs. 2 and 3")


def _schema_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("schema", help="write the wire messages' JSON Schemas to schemas/json/")
    p.add_argument("--check", action="store_true", help="only report drift; exit 1 if any")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="errxfer",
        description="Error transfer and correction between radar measurements, over Eclipse Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _experiment_parser(sub)
    _schema_parser(sub)
    return parser


def run_experiment(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from schemas.scenario import Scenario
    from services.experiment import report
    from services.experiment.montecarlo import sweep

    if args.runs < 1:
        raise SystemExit("errxfer experiment: --runs must be >= 1")
    if args.rho is not None and not all(0.0 <= r <= 1.0 for r in args.rho):
        raise SystemExit(f"errxfer experiment: every --rho must be in [0, 1], got {args.rho}")
    data = Scenario.load(args.scenario).model_dump(exclude_unset=True) if args.scenario else {}
    correlation = dict(data.get("correlation", {}))
    if args.correlation:
        correlation["model"] = args.correlation
    data["correlation"] = correlation
    if args.gain:
        data["gain"] = args.gain
    scenario = Scenario.model_validate(data)
    rhos: Sequence[float] | None = args.rho
    if rhos is None and "rho" not in correlation and "alpha_per_m" not in correlation:
        rhos = PAPER_RHOS

    start = time.perf_counter()
    total = scenario.steps * (len(rhos) if rhos is not None else 1)
    with tqdm(total=total, desc="experiment", unit="scan", disable=None, leave=False) as bar:
        results = sweep(scenario, rhos, args.runs, args.seed, progress=bar.update)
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


def run_schema(args: argparse.Namespace) -> int:
    from schemas import jsonschema

    if args.check:
        stale = jsonschema.drift()
        for name in stale:
            print(f"schemas/json/{name} differs from its model; run `errxfer schema`")
        return 1 if stale else 0
    for path in jsonschema.write():
        print(f"wrote {path}")
    return 0


COMMANDS = {"experiment": run_experiment, "schema": run_schema}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return COMMANDS[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
