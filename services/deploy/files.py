"""The IO edge of `errxfer deploy-config`: read the deployment, write what `plan` makes.

    {out}/zenoh/router.json5            the router config (no secret: checked in)
    {out}/secrets/credentials.txt       every identity's password (git-ignored, mode 600)
    {out}/secrets/env/{identity}.env    ERRXFER_USER, ERRXFER_PASSWORD, ERRXFER_TLS_ROOT_CA

Passwords are random (`secrets.token_urlsafe`, 192 bits); an identity already in the
credentials file keeps its password, so running it again only adds the new identities.
"""

from __future__ import annotations

import os
import secrets
import tomllib
from pathlib import Path

from errxfer.services.deploy.plan import (
    Deployment,
    credentials_text,
    env_text,
    identities,
    router_json5,
)


def load(path: Path) -> Deployment:
    with path.open("rb") as f:
        return Deployment.model_validate(tomllib.load(f))


def read_credentials(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    return dict(line.split(":", 1) for line in path.read_text(encoding="utf-8").split())


def _secret(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def write(deployment: Deployment, source: str, out: Path, router_only: bool = False) -> list[Path]:
    """Write the router config and (unless router_only) the secrets; the paths written."""
    router = out / "zenoh" / "router.json5"
    router.parent.mkdir(parents=True, exist_ok=True)
    router.write_text(router_json5(deployment, source), encoding="utf-8")
    if router_only:
        return [router]
    credentials = out / "secrets" / "credentials.txt"
    known = read_credentials(credentials)
    users = [i.user for i in identities(deployment)]
    passwords = {u: known.get(u) or secrets.token_urlsafe(24) for u in users}
    _secret(credentials, credentials_text(passwords))
    envs = []
    for user, password in passwords.items():
        envs.append(out / "secrets" / "env" / f"{user}.env")
        _secret(envs[-1], env_text(deployment, user, password))
    return [router, credentials, *envs]
