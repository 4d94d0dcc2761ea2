"""A deployment's identities and the router configuration that confines them: pure, data in and
json5 text out (the files are written by `services.deploy.files`).

Every identity is a user name at the router (`transport.auth.usrpwd`) and one ACL subject with
its own policy, `default_permission: deny`. What each may do:

    radar-{sensor}      put radar/{sensor}, radar_scan/{sensor}          (one per radar feed)
    gps-{reference}     put gps/{reference}                              (one per GPS feed)
    correction-{inst}   put corrected/{s}, corrected_scan/{s}, quality/{s} for the sensors s
                        it owns, rejected/correction and missed/correction; answer state/{s};
                        alive/correction/{inst} and alive/sensor/{s}; read everything
    tracker             put tracks/**, rejected/tracker, missed/tracker; alive/tracker/*; read
    viewer              put rejected/viewer, missed/viewer; alive/viewer/*; read everything
    simulator           put every feed of the deployment and truth/*; alive/simulator/*; read
    {reader}            read everything, write nothing

A writer of key K may also keep zenoh's recovery state for K (advanced publishers): declare its
cache's queryable, heartbeats and presence under K/@adv/pub/**, and reply from the cache, whose
replies carry the sample's own key K. Recovery and history (a restarted subscriber's catch-up) are
replies, so a writer that may `put` K but not `reply` on K loses every recovered sample. Every
writer learns which keys have subscribers and receives the recovery queries (egress
`declare_subscriber` and `query`: metadata only; what it may answer is bounded by its replies).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import Identifier
from errxfer.services.bus.settings import QUEUES, Endpoint

#: Where the router finds its files (the compose router mounts them here).
ROUTER_DIR = "/etc/zenoh"


class Deployment(BaseModel):
    """Who is on the bus: the feeds, the services, the readers (a TOML file, e.g.
    deploy/deployment.toml)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    root: str = Field(default="errxfer", description="root of every key expression")
    listen: list[Endpoint] = Field(
        default_factory=lambda: ["tls/0.0.0.0:7447"], description="the router's endpoints"
    )
    ca_path: str = Field(
        default="/etc/errxfer/ca.pem",
        description="where each service finds the CA certificate (written into its env file)",
    )
    sensors: list[Identifier] = Field(default_factory=list, description="radar feeds")
    references: list[Identifier] = Field(
        default_factory=list, description="GPS feeds of reference targets"
    )
    corrections: dict[Identifier, list[Identifier]] = Field(
        default_factory=dict, description="correction instances and the sensors each owns"
    )
    tracker: bool = Field(default=True, description="a tracker service")
    viewer: bool = Field(default=True, description="a viewer service")
    simulator: bool = Field(
        default=False, description="a simulator, which may write every feed of the deployment"
    )
    readers: list[Identifier] = Field(
        default_factory=list, description="read-only identities (remote clients, recorders)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> Deployment:
        Keys(self.root)  # validates the root
        idle = sorted(i for i, sensors in self.corrections.items() if not sensors)
        if idle:
            raise ValueError(f"correction instances that own no sensor: {idle}")
        owned = [s for sensors in self.corrections.values() for s in sensors]
        unknown = sorted(set(owned) - set(self.sensors))
        if unknown:
            raise ValueError(f"corrections own sensors that are not in `sensors`: {unknown}")
        twice = sorted({s for s in owned if owned.count(s) > 1})
        if twice:
            raise ValueError(f"sensors owned by more than one correction instance: {twice}")
        names = [i.user for i in identities(self)]
        clash = sorted({n for n in names if names.count(n) > 1})
        if clash:
            raise ValueError(f"identities named twice: {clash}")
        return self


@dataclass(frozen=True)
class Identity:
    """One user at the router and what its policy allows."""

    user: str
    writes: tuple[str, ...] = ()  # key expressions it puts (and replies on from its cache)
    answers: tuple[str, ...] = ()  # queryables it declares
    replies: tuple[str, ...] = ()  # keys its queryables reply on
    tokens: tuple[str, ...] = ()  # liveliness tokens it declares
    reads: bool = False  # subscribes to and queries everything under the root


def identities(d: Deployment) -> list[Identity]:
    """The deployment's identities, in a stable order (the ACL's order)."""
    k = Keys(d.root)

    def feeds(sensors: list[str], references: list[str]) -> tuple[str, ...]:
        radar = [x for s in sensors for x in (k.radar(s), k.radar_scan(s))]
        return (*radar, *(k.gps(r) for r in references))

    out = [Identity(f"radar-{s}", writes=feeds([s], [])) for s in d.sensors]
    out += [Identity(f"gps-{r}", writes=feeds([], [r])) for r in d.references]
    for instance, sensors in d.corrections.items():
        corrected = [
            x for s in sensors for x in (k.corrected(s), k.corrected_scan(s), k.quality(s))
        ]
        out.append(
            Identity(
                f"correction-{instance}",
                writes=(*corrected, k.rejected("correction"), k.missed("correction")),
                answers=(k.state(),),
                replies=tuple(k.state(s) for s in sensors),
                tokens=(k.alive("correction", instance), *(k.alive("sensor", s) for s in sensors)),
                reads=True,
            )
        )
    writes: tuple[str, ...]
    if d.tracker:
        writes = (f"{d.root}/tracks/**", k.rejected("tracker"), k.missed("tracker"))
        out.append(Identity("tracker", writes=writes, tokens=(k.alive("tracker"),), reads=True))
    if d.viewer:
        writes = (k.rejected("viewer"), k.missed("viewer"))
        out.append(Identity("viewer", writes=writes, tokens=(k.alive("viewer"),), reads=True))
    if d.simulator:
        writes = (*feeds(d.sensors, d.references), k.truth())
        out.append(Identity("simulator", writes=writes, tokens=(k.alive("simulator"),), reads=True))
    out += [Identity(r, reads=True) for r in d.readers]
    return out


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": key_exprs,
    }


def access_control(d: Deployment) -> dict[str, Any]:
    """The router's `access_control` section: one subject and one policy per identity."""
    every = [f"{d.root}/**", f"{d.root}/**/@adv/**"]
    shared = [
        _rule(
            "read",
            "ingress",
            ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            every,
        ),
        # An advanced subscriber declares its presence under {key_expr}/@adv/sub/**.
        _rule("announce_subscriber", "ingress", ["liveliness_token"], [f"{d.root}/**/@adv/sub/**"]),
        _rule("deliver", "egress", ["put", "reply", "liveliness_token"], every),
        _rule("learn", "egress", ["declare_subscriber", "query"], every),
    ]
    rules, policies = list(shared), []
    for i in identities(d):
        own: list[str] = ["read", "announce_subscriber", "deliver"] if i.reads else []
        own += ["learn"] if i.writes or i.answers else []
        mine = []
        if i.writes:
            mine.append(_rule(f"{i.user}/write", "ingress", ["put", "reply"], list(i.writes)))
            mine.append(
                _rule(
                    f"{i.user}/recovery",
                    "ingress",
                    ["declare_queryable", "put", "liveliness_token"],
                    [f"{w}/@adv/pub/**" for w in i.writes],
                )
            )
        if i.answers:
            mine.append(
                _rule(f"{i.user}/answer", "ingress", ["declare_queryable"], list(i.answers))
            )
            mine.append(_rule(f"{i.user}/reply", "ingress", ["reply"], list(i.replies)))
        if i.tokens:
            mine.append(_rule(f"{i.user}/alive", "ingress", ["liveliness_token"], list(i.tokens)))
        rules += mine
        policies.append({"rules": own + [r["id"] for r in mine], "subjects": [i.user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": i.user, "usernames": [i.user]} for i in identities(d)],
        "policies": policies,
    }


def router_config(d: Deployment) -> dict[str, Any]:
    """The whole router configuration: TLS listener, usrpwd auth, the ACL, no multicast."""
    transport: dict[str, Any] = {
        "link": {
            "tls": {
                "listen_certificate": f"{ROUTER_DIR}/tls/router.pem",
                "listen_private_key": f"{ROUTER_DIR}/tls/router-key.pem",
                "root_ca_certificate": f"{ROUTER_DIR}/tls/ca.pem",
                "enable_mtls": False,
            }
        },
        "auth": {"usrpwd": {"dictionary_file": f"{ROUTER_DIR}/credentials.txt"}},
    }
    for path, value in QUEUES.items():
        node = transport
        *parents, leaf = path.removeprefix("transport/").split("/")
        for chunk in parents:
            node = node.setdefault(chunk, {})
        node[leaf] = value
    return {
        "mode": "router",
        "listen": {"endpoints": list(d.listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": transport,
        "access_control": access_control(d),
    }


def router_json5(d: Deployment, source: str) -> str:
    """router_config as json5 text, with a header saying where it came from."""
    header = (
        f"// Generated by `errxfer deploy-config {source}`: edit that file, not this one.\n"
        "// errxfer's zenoh router: TLS, user/password identities (one per feed and service)\n"
        "// and access control with default deny; what each identity may do: deploy/README.md.\n"
        "// Run by zenohd (`zenohd -c /etc/zenoh/router.json5`) or `errxfer router\n"
        "// --zenoh-config router.json5`; it reads credentials.txt and tls/ beside it.\n"
    )
    text = json.dumps(router_config(d), indent=2)
    # Lists of strings on one line each: a rule reads as one block.
    text = re.sub(
        r"\[\n\s*((?:\"[^\"]*\",?\n\s*)+)\]",
        lambda m: (
            "["
            + ", ".join(x.strip().rstrip(",") for x in m.group(1).split("\n") if x.strip())
            + "]"
        ),
        text,
    )
    return header + text + "\n"


def credentials_text(passwords: dict[str, str]) -> str:
    """zenoh's usrpwd dictionary: one `user:password` a line."""
    return "".join(f"{user}:{pw}\n" for user, pw in passwords.items())


def env_text(d: Deployment, user: str, password: str) -> str:
    """One service's or feed's env file: its identity, its password, the CA to trust."""
    return (
        f"# The identity {user} at the router; generated by errxfer deploy-config: keep secret.\n"
        f"ERRXFER_USER={user}\n"
        f"ERRXFER_PASSWORD={password}\n"
        f"ERRXFER_TLS_ROOT_CA={d.ca_path}\n"
    )
