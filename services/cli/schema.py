"""`errxfer schema`: the wire messages' JSON Schemas and Arrow schemas, written or checked."""

from __future__ import annotations

import argparse

from errxfer.services.cli.options import command


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "schema",
        "write the JSON Schemas (schemas/json/) and Arrow schemas (schemas/arrow/)",
        [
            "errxfer schema  # after changing a message in schemas/messages.py",
            "errxfer schema --check  # CI: exit 1 if a checked-in schema has drifted",
        ],
    )
    p.set_defaults(run=run)
    p.add_argument("--check", action="store_true", help="only report drift; exit 1 if any")


def run(args: argparse.Namespace) -> int:
    from errxfer.schemas import jsonschema

    if args.check:
        stale = jsonschema.drift()
        for name in stale:
            print(f"schemas/{name} differs from its model; run `errxfer schema`")
        return 1 if stale else 0
    for path in jsonschema.write():
        print(f"wrote {path}")
    return 0
