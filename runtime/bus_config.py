"""How a process joins the bus, as a deployment's [bus] and [router] tables say: the configs, their
checks and the router's access rules, with no Zenoh import (runtime/bus.py opens the sessions), so that
reading a deployment file costs no Zenoh.

Default on one machine: loopback only, multicast scouting off, explicit endpoints, and every process a
peer that also listens on a free loopback port (configs/sim.toml): the router that `tt up` starts
introduces the peers, and they then talk directly, without the router's hop. In realtime that matters:
a router on the normal scheduler behind the realtime-priority services delayed the 500 Hz arm states by
15 ms and more. (A client of the router is the other choice, `mode = "client"`, with no `listen`.) For
several hosts the same table names the remote router.

Secured by default (`auth = "tls"`): every process joins with the credentials of its own identity (its
service name; runtime/credentials.py), and every session, the router's included, applies the same
access-control rules, derived from the process graph of interfaces/graph.py: an identity may publish
exactly the keys it declares, subscribe to the keys it declares, nothing else (docs/security.md).
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from interfaces import graph, keys
from runtime.config import load_config
from runtime.credentials import CredentialsError, Identity, identity_from

MODES = ("peer", "client", "router")
AUTH_MODES = ("tls", "none")
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus."""

    mode: str = "client"  #: zenoh mode: client (through the router), peer or router
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)  #: endpoints to connect to
    listen: tuple[str, ...] = ()  #: endpoints to listen on (a router listens; peers need not)
    #: "tls": every process proves its identity (mutual TLS, a certificate per identity, plus user/password)
    #: and the access-control rules of `access_control()` apply; "none": an open bus (tests of other things)
    auth: str = "tls"
    credentials: str = ""  #: directory of credentials (runtime/credentials.py); `--credentials DIR` overrides
    connect_timeout_ms: int = 5000  #: give up connecting after this long, with a clear error

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"bus.mode: {self.mode!r} is not one of {MODES}")
        if self.auth not in AUTH_MODES:
            raise ValueError(f"bus.auth: {self.auth!r} is not one of {AUTH_MODES}")
        for name in ("connect", "listen"):
            _check_endpoints(f"bus.{name}", getattr(self, name))
            if self.auth == "tls":
                plain = [e for e in getattr(self, name) if not e.startswith("tls/")]
                if plain:
                    raise ValueError(f"bus.{name}: {plain[0]!r} carries no identity; with bus.auth = \"tls\" every "
                                     f"endpoint is a tls/ one (e.g. 'tls/127.0.0.1:7447')")
        if self.connect_timeout_ms <= 0:
            raise ValueError("bus.connect_timeout_ms must be positive")

    def identity(self, name: str) -> Identity | None:
        """Identity `name`'s credentials, or None on an open bus; CredentialsError names what is missing."""
        if self.auth == "none":
            return None
        if not self.credentials:
            raise CredentialsError(f"bus.credentials: no credentials for {name!r}. This deployment authenticates "
                                   f"every process (bus.auth = \"tls\"): pass --credentials DIR (`tt credentials "
                                   f"DIR` makes them; `tt up` and `tt bench` make fresh ones per run)")
        return identity_from(Path(self.credentials), name)

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> BusConfig:
        return load_config(cls, table, "bus")

ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def _check_endpoints(where: str, endpoints: tuple[str, ...]) -> None:
    for endpoint in endpoints:
        if not isinstance(endpoint, str) or not ENDPOINT_RE.fullmatch(endpoint):
            raise ValueError(f"{where}: {endpoint!r} is not an endpoint like 'tcp/127.0.0.1:7447'")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of zenoh-python's examples, which override the config file's [bus] table."""
    parser.add_argument("-e", "--connect", action="append", help="endpoint to connect to (repeatable)")
    parser.add_argument("-l", "--listen", action="append", help="endpoint to listen on (repeatable)")
    parser.add_argument("--mode", choices=MODES, help="zenoh mode")
    parser.add_argument("--credentials", type=Path, metavar="DIR",
                        help="this deployment's credentials (`tt credentials DIR`); overrides bus.credentials")


def bus_from_arguments(bus: BusConfig, args: argparse.Namespace) -> BusConfig:
    changes: dict[str, Any] = {}
    if args.connect:
        changes["connect"] = tuple(args.connect)
    if args.listen:
        changes["listen"] = tuple(args.listen)
    if args.mode:
        changes["mode"] = args.mode
    if getattr(args, "credentials", None):
        changes["credentials"] = str(args.credentials)
    return replace(bus, **changes)


@dataclass(frozen=True)
class RouterConfig:
    """The bus's router (`tt router`, a Python session in router mode, also under docker compose). It
    authenticates and applies the access rules as every session of the deployment does ([bus] auth)."""

    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)

    def __post_init__(self) -> None:
        _check_endpoints("router.listen", self.listen)
        if not self.listen:
            raise ValueError("router.listen: the router needs at least one endpoint to listen on")

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> RouterConfig:
        return load_config(cls, table, "router")


#: Every identity on the bus: the services, the router and the operator's tools.
IDENTITIES: tuple[str, ...] = (*(s.name for s in graph.SERVICES), graph.ROUTER, graph.OPERATOR.name)
#: What a session may receive (Zenoh access-control message kinds), by what it does.
_PUBLISH = ["put", "delete"]
_SUBSCRIBE = ["declare_subscriber"]
_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]
_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"]


def session_config(bus: BusConfig, identity: Identity | None, *, mode: str | None = None,
                   listen: tuple[str, ...] | None = None, connect: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The zenoh configuration of one session as a JSON-able dict: mode, endpoints and, with credentials,
    mutual TLS, user/password and the access-control rules (`tt router --print-config` prints the router's).

    `mode`, `listen` and `connect` override the [bus] table's (the router listens on [router] listen)."""
    mode = mode or bus.mode
    listen = bus.listen if listen is None else listen
    connect = bus.connect if connect is None else connect
    cfg: dict[str, Any] = {
        "mode": mode,
        # Of two peers that the router introduces, only the one with the greater id opens the link: when both
        # opened one at once, a TLS handshake's length let both links fail now and then (1 run in 4), and the
        # two never talked
        "scouting": {"multicast": {"enabled": False},
                     "gossip": {"autoconnect_strategy": {"peer": {"to_peer": "greater-zid", "to_router": "always"}}}},
        "connect": {"endpoints": list(connect), "timeout_ms": bus.connect_timeout_ms},
        "listen": {"endpoints": list(listen)},
    }
    if identity is None:
        return cfg
    usrpwd: dict[str, str] = {"user": identity.name, "password": identity.password}
    if listen or mode == "router":
        if identity.users is None:
            raise CredentialsError(f"credentials: {identity.ca.parent / 'users.txt'} is missing: {identity.name} "
                                   f"listens, so it checks who connects against that dictionary")
        usrpwd["dictionary_file"] = str(identity.users)
    cfg["transport"] = {
        "auth": {"usrpwd": usrpwd},
        "link": {"tls": {
            "root_ca_certificate": str(identity.ca), "enable_mtls": True, "verify_name_on_connect": False,
            "listen_private_key": str(identity.private_key), "listen_certificate": str(identity.certificate),
            "connect_private_key": str(identity.private_key), "connect_certificate": str(identity.certificate),
        }},
    }
    cfg["access_control"] = access_control()
    return cfg


def access_control() -> dict[str, Any]:
    """Zenoh access-control rules that let each identity do exactly what interfaces/graph.py declares.

    Deny by default. Rules are checked where a message arrives (ingress), against the certificate name of
    the process at the other end of the link: so a put by X on key K passes only if X declares K, whether
    it comes straight from X's session (a peer link) or through nobody else. The router forwards only what
    its own ingress rules passed, so what arrives from the router is allowed. Sending (egress) is allowed:
    the receiver decides. Wildcards in a put's key are not in any allowed key, so they are refused.
    """
    rules: list[dict[str, Any]] = [
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": _ALL, "key_exprs": ["**"]},
        {"id": "router", "permission": "allow", "flows": ["ingress"], "messages": _ALL, "key_exprs": ["**"]},
        {"id": "watch", "permission": "allow", "flows": ["ingress"], "messages": _WATCH,
         "key_exprs": ["tt/alive/**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": name, "cert_common_names": [name]} for name in IDENTITIES]
    policies: list[dict[str, Any]] = [
        {"rules": ["send", "watch"], "subjects": list(IDENTITIES)},
        {"rules": ["router"], "subjects": [graph.ROUTER]},
    ]
    for participant in (*graph.SERVICES, graph.OPERATOR):
        name = participant.name
        own: list[dict[str, Any]] = []
        publishes = sorted({link.key for link in participant.publishes})
        subscribes = sorted({link.key for link in participant.subscribes})
        if participant is graph.OPERATOR:  # the operator reads everything and asks every service
            subscribes = ["tt/**"]
            own.append({"messages": ["query"], "key_exprs": [keys.ADMIN_COUNTERS]})
        else:
            own.append({"messages": ["liveliness_token", "reply"], "key_exprs": [keys.alive_key(name)]})
            own.append({"messages": ["declare_queryable", "reply"], "key_exprs": [keys.admin_counters_key(name)]})
        if publishes:
            own.append({"messages": _PUBLISH, "key_exprs": publishes})
        if subscribes:
            own.append({"messages": _SUBSCRIBE, "key_exprs": subscribes})
        ids = []
        for i, grant in enumerate(own):
            rule_id = f"{name}_{i}"
            rules.append({"id": rule_id, "permission": "allow", "flows": ["ingress"], **grant})
            ids.append(rule_id)
        policies.append({"rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
