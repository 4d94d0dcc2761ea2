"""`errxfer deploy-config`: a deployment file to the router's ACL, credentials and env files."""

from __future__ import annotations

import argparse
from pathlib import Path

from errxfer.services.cli.options import command, from_file


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "deploy-config",
        "a deployment file -> the router config (ACL), credentials and one env file per identity",
        [
            "errxfer deploy-config deploy/deployment.toml  # write deploy/zenoh and deploy/secrets",
            "errxfer deploy-config deploy/deployment.toml --check  # CI: is the ACL up to date?",
            "errxfer deploy-config site.toml --out /etc/errxfer",
        ],
    )
    p.set_defaults(run=run)
    p.add_argument("deployment", type=Path, help="the deployment, TOML (deploy/deployment.toml)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("deploy"),
        metavar="OUT",
        help="writes OUT/zenoh/router.json5 and OUT/secrets/",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="only compare OUT/zenoh/router.json5 with the deployment; exit 1 if it differs",
    )


def run(args: argparse.Namespace) -> int:
    from errxfer.services.deploy import files
    from errxfer.services.deploy.plan import router_json5

    deployment = from_file(args.deployment, files.load)
    if args.check:
        router = args.out / "zenoh" / "router.json5"
        expected = router_json5(deployment, str(args.deployment))
        if not router.is_file() or router.read_text(encoding="utf-8") != expected:
            print(f"{router} differs from {args.deployment}; run errxfer deploy-config")
            return 1
        return 0
    for path in files.write(deployment, str(args.deployment), args.out):
        print(f"wrote {path}")
    return 0
